"""`python -m benchmarks.openpi_clients`: the openpi endpoint under several clients, in one run.

openpi's own policy server runs `infer` on its event loop (openpi issue #717), so one client's
inference stalls every other connection, and it sends a client the server's traceback (#1039).
This starts `geact serve --openpi-port` and drives it with openpi-client's own
WebsocketClientPolicy: 1 client back to back, then `--clients` clients at once (one thread and one
connection each), each the same number of calls; then every client sends a bad observation and the
text it gets back is checked for a traceback. Prints throughput (calls/s) and p50/p90 per run and
the ratio N clients / 1 client. Never while a training job runs.

    python -m benchmarks.openpi_clients --preset small --clients 4 --calls 20
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from geact_proto import percentiles

from benchmarks.soak.server import ServerUnderTest
from services.launcher import ServeSettings, free_port

CAMS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def aloha_obs(seed: int) -> dict:
    """What openpi's ALOHA examples send: uint8 CHW 224x224 images, 14 joint values, a prompt."""
    rng = np.random.default_rng(seed)
    return {"images": {c: rng.integers(0, 256, (3, 224, 224), dtype=np.uint8) for c in CAMS},
            "state": rng.normal(0, 0.1, 14), "prompt": "pick up the red cube with the left arm"}


def _client(port: int):
    from openpi_client import websocket_client_policy

    return websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)


def run_clients(port: int, clients: int, calls: int) -> dict:
    """`clients` connections, `calls` back-to-back infers each, all started together."""
    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    conns = [_client(port) for _ in range(clients)]
    start = threading.Barrier(clients)

    def work(i: int) -> None:
        c = conns[i]
        start.wait()
        for k in range(calls):
            t = time.perf_counter()
            try:
                out = c.infer(aloha_obs(1000 * i + k))
                assert out["actions"].shape[0] == 52
            except Exception as e:
                with lock:
                    errors.append(f"{type(e).__name__}: {e}"[:200])
                continue
            with lock:
                lat.append((time.perf_counter() - t) * 1e3)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for c in conns:
        c._ws.close()
    q = percentiles(lat, digits=1)
    return {"clients": clients, "calls": len(lat), "errors": errors, "wall_s": round(wall, 2),
            "calls_per_s": round(len(lat) / wall, 2), "p50_ms": q["p50"], "p90_ms": q["p90"]}


def bad_observations(port: int, clients: int) -> list[str]:
    """What each client is told for an observation without its state: the server's text frame."""
    said = []
    for i in range(clients):
        c = _client(port)
        try:
            c.infer({k: v for k, v in aloha_obs(i).items() if k != "state"})
            said.append("(no error: the bad observation was accepted)")
        except Exception as e:
            said.append(str(e))
        finally:
            c._ws.close()
    return said


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.openpi_clients", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--calls", type=int, default=20, help="calls per client (after 2 warm-up calls)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    ap.add_argument("--out", default=None, help="also write the figures here (JSON)")
    a = ap.parse_args(argv)
    port = free_port()
    stack = ServerUnderTest(ServeSettings(preset=a.preset, torch_threads=a.threads, openpi_port=port))
    try:
        stack.start()
        stack.wait_ready()
        run_clients(port, 1, 2)  # warm-up
        one = run_clients(port, 1, a.calls)
        many = run_clients(port, a.clients, a.calls)
        said = bad_observations(port, a.clients)
    finally:
        stack.stop()
    ratio = many["calls_per_s"] / one["calls_per_s"]
    tracebacks = sum("Traceback" in s or 'File "' in s for s in said)
    print("| clients | calls | calls/s | p50 (ms) | p90 (ms) | errors |\n|---:|---:|---:|---:|---:|---:|")
    for r in (one, many):
        print(f"| {r['clients']} | {r['calls']} | {r['calls_per_s']} | {r['p50_ms']} | {r['p90_ms']} | "
              f"{len(r['errors'])} |")
    print(f"\n{a.clients} clients / 1 client throughput: {ratio:.2f}x")
    print(f"a bad observation (no state), as each client is told; tracebacks: {tracebacks} of {len(said)}")
    if said:  # openpi-client prefixes "Error in inference server:"; the server's own first line follows
        print("    " + " | ".join(said[0].splitlines()[1:2]))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"preset": a.preset, "one": one, "many": many, "ratio": round(ratio, 3),
                                           "bad_observation_replies": said}, indent=1))
    return 0 if tracebacks == 0 and not one["errors"] and not many["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
