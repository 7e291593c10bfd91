"""Worker counters: exact under concurrent updates, exposed on the worker's own /metrics, one port
per worker when `geact serve --worker-metrics-port` asks for it."""

from __future__ import annotations

import threading

import httpx

from services.launcher import ServeSettings, Stack, parse_replicas
from services.worker_metrics import WorkerMetrics


def test_counters_are_exact_under_concurrent_updates():
    m = WorkerMetrics("w1", "svp", ["encode", "plan", "decode"], model="geact-debug", queued=lambda: 3)
    threads, per = 8, 5000

    def hammer(i: int) -> None:
        for _ in range(per):
            m.served.labels("plan").inc()
            m.errors.labels("encode", "invalid_argument" if i % 2 else "timeout").inc()

    ts = [threading.Thread(target=hammer, args=(i,)) for i in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert m.total("served") == threads * per and m.total("errors") == threads * per
    text = m.exposition().decode()
    assert f'geact_worker_served_total{{stage="plan"}} {float(threads * per)}' in text
    assert 'geact_worker_served_total{stage="decode"} 0.0' in text  # every stage's series exists from the start
    assert 'geact_worker_errors_total{code="timeout",stage="encode"} 20000.0' in text
    assert 'geact_worker_info{kind="svp",model="geact-debug",worker_id="w1"} 1.0' in text
    assert "geact_worker_queued 3.0" in text


def test_metrics_served_on_their_own_port():
    m = WorkerMetrics("w2", "idm", ["idm"])
    port = m.serve(0)
    try:
        m.served.labels("idm").inc(2)
        r = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5)
        assert r.status_code == 200 and 'geact_worker_served_total{stage="idm"} 2.0' in r.text
    finally:
        m.close()


def test_serve_gives_each_worker_its_own_metrics_port():
    stack = Stack(ServeSettings(preset="debug", replicas=parse_replicas("idm=2"), worker_metrics_port=9300))
    calls = []

    def spawn(name, args):
        calls.append((name, args))
        stack.children.append((name, None))

    stack._spawn = spawn
    stack.start()
    ports = {name: args[args.index("--metrics-port") + 1] for name, args in calls if "--metrics-port" in args}
    assert ports == {"grounding-0": "9300", "svp-0": "9301", "idm-0": "9302", "idm-1": "9303"}
    assert stack.metrics_urls["idm-1"] == "http://127.0.0.1:9303/metrics"
    assert "--metrics-port" not in calls[0][1]  # the gateway has /metrics on its HTTP port
