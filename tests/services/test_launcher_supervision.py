"""`geact serve` never reports ready for something that is not its own stack, and a dying child
takes the stack down with it, loudly (services/launcher.py, services/ports.py).

The children here are stand-ins (Stack.command substituted): a few lines of Python that answer
/readyz like the gateway or print and exit like a failing worker, so each case runs in seconds
and without torch."""

import os
import signal
import socket
import sys
import threading

import pytest

import services.launcher as launcher
from services.launcher import ServeSettings, Stack, free_port
from services.ports import check_free, endpoint_port, port_taken

# A gateway stand-in: answers /readyz with the instance id it was given (argv[1]) on port argv[2].
GATEWAY = """
import http.server, json, sys
inst, port = sys.argv[1], int(sys.argv[2])
class H(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        body = json.dumps({"ready": True, "instance": inst}).encode()
        self.send_response(200); self.send_header("content-type", "application/json"); self.end_headers()
        self.wfile.write(body)
    def log_message(self, *a): pass
print("stand-in gateway up", flush=True)
http.server.HTTPServer(("127.0.0.1", port), H).serve_forever()
"""
SLEEPER = "import time; print('stand-in worker up', flush=True); time.sleep(600)"


def _settings(**kw) -> ServeSettings:
    return ServeSettings(preset="debug", http_port=free_port(), zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                         ready_timeout_s=60, grace_s=2, **kw)


def _stand_ins(monkeypatch, worker_code: str, gateway_code: str = GATEWAY, instance: str | None = None):
    """Children become stand-ins; `instance` replaces the id the gateway stand-in reports."""
    started = []

    def command(self, args):
        started.append(args[:2])
        if args[0] == "gateway":
            return [sys.executable, "-c", gateway_code, instance or self.instance, str(self.s.http_port)]
        return [sys.executable, "-c", worker_code]

    monkeypatch.setattr(Stack, "command", command)
    return started


def _in_thread(monkeypatch, s: ServeSettings):
    """run_stack in a thread (it blocks until stopped) with its SIGTERM handler captured: calling
    `sigterm()` is what `kill -TERM` on the launcher does."""
    handlers = {}
    monkeypatch.setattr(launcher.signal, "signal", lambda sig, h: handlers.__setitem__(sig, h))
    rc = {}
    t = threading.Thread(target=lambda: rc.setdefault("rc", launcher.run_stack(s)), daemon=True)
    t.start()
    return t, rc, lambda: handlers[signal.SIGTERM]()


def _until(capsys, pred, t, seconds=60.0) -> str:
    """Output until pred(output) holds or the launcher thread ends; the deadline only catches a
    launcher that hangs (never reports)."""
    seen, tick = "", threading.Event()
    for _ in range(int(seconds / 0.1)):
        seen += capsys.readouterr().out
        if pred(seen) or not t.is_alive():
            break
        tick.wait(0.1)
    return seen


def _run(monkeypatch, capsys, s: ServeSettings, seconds: float = 60.0) -> tuple[object, str]:
    """run_stack to its end: (exit status, output). A launcher still running after `seconds` (the
    hang a broken check causes: serving on for ever) is SIGTERMed and reported as status None."""
    t, rc, sigterm = _in_thread(monkeypatch, s)
    t.join(seconds)
    if t.is_alive():
        sigterm()
        t.join(30)
        return None, capsys.readouterr().out
    return rc["rc"], capsys.readouterr().out


@pytest.fixture
def listener():
    """A TCP port someone else holds (this test process)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def test_endpoint_ports():
    assert endpoint_port("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert endpoint_port("tcp/[::1]:7447") == ("::1", 7447)
    assert endpoint_port("unixsock-stream//tmp/z.sock") is None


def test_a_taken_port_is_named_with_its_holder(listener):
    assert port_taken("127.0.0.1", free_port()) is None
    who = port_taken("127.0.0.1", listener)
    assert who is not None and f"pid {os.getpid()}" in who, who
    (msg,) = check_free([("--http-port", "127.0.0.1", listener)])
    assert f"--http-port: port {listener} on 127.0.0.1 is taken" in msg


@pytest.mark.parametrize("field", ["http_port", "openpi_port", "zenoh_listen"])
def test_serve_refuses_a_taken_port_before_starting_anything(monkeypatch, capsys, listener, field):
    started = _stand_ins(monkeypatch, SLEEPER)
    value = f"tcp/127.0.0.1:{listener}" if field == "zenoh_listen" else listener
    s = _settings(**({"openpi_port": free_port()} if field != "openpi_port" else {}))
    s = ServeSettings(**{**s.__dict__, field: value})
    rc, out = _run(monkeypatch, capsys, s, seconds=30)
    assert rc == 2, out
    assert f"port {listener} on 127.0.0.1 is taken" in out and "held by pid" in out, out
    assert started == [] and "ready at" not in out


def test_ready_only_for_its_own_gateway(monkeypatch, capsys):
    """Another server answering /readyz 200 (here: a stand-in with someone else's instance id) is
    not this stack: no "ready", exit 1 (the old launcher printed ready for it)."""
    _stand_ins(monkeypatch, SLEEPER, instance="someone-else")
    rc, out = _run(monkeypatch, capsys, _settings(), seconds=30)
    assert rc == 1, out
    assert "answered by another server (instance 'someone-else'" in out and "ready at" not in out, out


def test_ready_when_its_gateway_answers_then_sigterm_stops_cleanly(monkeypatch, capsys):
    _stand_ins(monkeypatch, SLEEPER)
    stopped = []
    real_stop = Stack.stop
    monkeypatch.setattr(Stack, "stop", lambda self: (stopped.append(self), real_stop(self)))
    t, rc, sigterm = _in_thread(monkeypatch, _settings())
    seen = _until(capsys, lambda out: "ready at" in out, t)
    assert "ready at" in seen, seen
    sigterm()
    t.join(30)
    assert not t.is_alive() and rc["rc"] == 0
    assert all(p.poll() is not None for _, p in stopped[0].children)


def test_a_worker_that_dies_while_starting_stops_the_stack_with_its_last_lines(monkeypatch, capsys):
    # The gateway stand-in never answers 200 for want of workers: here it is a sleeper too.
    crash = "print('loading the checkpoint', flush=True); print('RuntimeError: boom', flush=True); raise SystemExit(3)"
    _stand_ins(monkeypatch, crash, gateway_code=SLEEPER)
    stopped = []
    real_stop = Stack.stop
    monkeypatch.setattr(Stack, "stop", lambda self: (stopped.append(self), real_stop(self)))
    rc, out = _run(monkeypatch, capsys, _settings(), seconds=30)
    assert rc == 1, out
    assert "died before the stack was ready" in out and "exited with 3" in out, out
    assert "| RuntimeError: boom" in out and "| loading the checkpoint" in out, out
    assert all(p.poll() is not None for _, p in stopped[0].children), "the rest of the stack still runs"


def test_a_worker_that_dies_later_stops_the_stack_unless_keep_going(monkeypatch, capsys):
    late = "import time; print('serving', flush=True); time.sleep(1.5); print('worker: out of memory', flush=True); " \
           "raise SystemExit(9)"
    _stand_ins(monkeypatch, late)
    stopped = []
    real_stop = Stack.stop
    monkeypatch.setattr(Stack, "stop", lambda self: (stopped.append(self), real_stop(self)))
    rc, out = _run(monkeypatch, capsys, _settings(), seconds=30)
    assert rc == 1, out
    assert "ready at" in out and "exited with 9" in out and "| worker: out of memory" in out, out
    assert "stopping the rest of the stack" in out
    gateway = dict(stopped[0].children)["gateway"]
    assert gateway.poll() is not None, "the gateway outlived the dead worker"


def test_keep_going_leaves_a_dead_worker_to_a_supervisor(monkeypatch, capsys):
    _stand_ins(monkeypatch, "import time; time.sleep(1.0); raise SystemExit(9)")
    t, rc, sigterm = _in_thread(monkeypatch, _settings(keep_going=True))
    seen = _until(capsys, lambda out: out.count("exited with 9") >= 3, t)  # all three workers gone
    assert t.is_alive() and seen.count("exited with 9") == 3, f"keep_going stopped the stack: {seen}"
    sigterm()
    t.join(30)
    assert rc["rc"] == 0 and "stopping the rest" not in seen


def test_readyz_and_healthz_report_the_instance():
    """The gateway side of the handshake (services/gateway/routes.py)."""
    from tests.fixtures.gateway import stub_gateway

    with stub_gateway(instance_id="abc123") as c:
        assert c.get("/healthz").json() == {"status": "ok", "instance": "abc123"}
        assert c.get("/readyz").json()["instance"] == "abc123"
