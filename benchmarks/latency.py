"""`python -m benchmarks.latency`: the served path against the fastest in-process figure, in one run.

Interleaved in blocks so machine drift hits every path alike, back to back as a robot calls:

  in process   Policy.act on one observation, the given --runtime and torch threads (what `geact bench`
               reports as that runtime); the model lives in this process
  POST /act    through `geact serve` (same preset and runtime; --worker-threads per worker), msgpack
  Zenoh        the robot's observation put / action subscription through the same stack
  /act+future  POST /act with return_future: the chunk's latency, its frames fetched on another thread
               (as the console does) while the next call goes out

The in-process path is also timed once before the stack starts, and every block records how many
CPU cores the stack's processes kept busy meanwhile: if the interleaved in-process row is slower
than the one before the stack, that column says whether the stack is what it pays for.

Then --robots robots at once (POST /act, one thread each): throughput against one robot, p90. Each
served reply's timing_ms splits a call into per-stage compute, queue (waiting for the worker) and
hop (Zenoh + serialization); the table prints their medians. The ratios come last: served / in
process (the target <= 1.3x) and futures on / off (<= 1.10x). Never while a training job runs.

    python -m benchmarks.latency --preset small --runtime default --threads 2 --worker-threads 1 --calls 30
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import httpx

from geact_proto import ActionChunk, packb, percentiles, unpackb
from geact_proto.client import ZenohPolicyClient

from benchmarks.soak.server import ServerUnderTest
from services.launcher import ServeSettings, parse_replicas, parse_threads, replicas_text

HEADERS = {"content-type": "application/msgpack", "accept": "application/msgpack"}


def _row(xs: list[float]) -> dict:
    q = percentiles(xs, digits=1)
    return {"p50_ms": q["p50"], "p90_ms": q["p90"], "n": len(xs)}


class InProcess:
    """The model in this process (what `geact bench` reports as --runtime): built once, before the stack
    starts, and timed both then and interleaved with the served paths."""

    def __init__(self, preset: str, runtime: str, threads: int):
        import torch

        from geact_server.bench import synthetic_observation
        from geact_server.policy import Policy

        torch.set_num_threads(threads)
        self.obs = synthetic_observation()
        self.policy = Policy.from_preset(preset).set_runtime(runtime)

    def times(self, calls: int) -> list[float]:
        """Policy.act latencies (ms), back to back."""
        out = []
        for _ in range(calls):
            t = time.perf_counter()
            self.policy.act(self.obs)
            out.append((time.perf_counter() - t) * 1e3)
        return out


class Paths:
    """One callable per path; each returns the reply's timing_ms (or {} in process)."""

    def __init__(self, local: InProcess, stack: ServerUnderTest):
        self.obs, self.policy = local.obs, local.policy
        self.http = httpx.Client(timeout=120)
        self.url = stack.url
        body = {**self.obs.to_wire(), "robot_id": "bench"}  # POST /act's body is the observation itself
        self.body = packb(body)
        self.body_future = packb({**body, "return_future": True})
        self.zenoh = ZenohPolicyClient(stack.endpoint, timeout=120.0, robot_id="bench-z")
        self.fetches: list[threading.Thread] = []
        self.decoded = self.superseded = 0  # the futures' fates (a robot's newer decode replaces its queued one)

    def inprocess(self) -> dict:
        self.policy.act(self.obs)
        return {}

    def _post(self, body: bytes) -> ActionChunk:
        r = self.http.post(f"{self.url}/act", content=body, headers=HEADERS)
        r.raise_for_status()
        return ActionChunk.from_wire(unpackb(r.content, field="chunk"))

    def act(self) -> dict:
        return dict(self._post(self.body).timing_ms)

    def act_future(self) -> dict:
        """The chunk's latency only: its frames are decoded after it and fetched on another thread (as
        the console does), so the next call meets that decode on the svp worker, as a robot would."""
        chunk = self._post(self.body_future)
        t = threading.Thread(target=self._fetch, args=(chunk.chunk_id,), daemon=True)
        t.start()
        self.fetches.append(t)
        return dict(chunk.timing_ms)

    def settle(self) -> None:
        """Wait for the frames still being decoded, so the next path's block does not pay for them."""
        for t in self.fetches:
            t.join()
        self.fetches.clear()

    def _fetch(self, chunk_id: str) -> None:
        """Until the frames are there: a 503 is "still decoding after wait_s" (ask again), anything else
        but 200 is a failure. (This once asked with wait_s 60, above the route's 30 s bound: every fetch
        came back 422 at once, settle() waited for nothing, and the decodes ran on into the next paths'
        blocks; the in-process row paid for them: 1.2-1.6 s against 141-149 ms before the stack.)"""
        with httpx.Client(timeout=120) as c:
            while True:
                r = c.get(f"{self.url}/futures/{chunk_id}", params={"wait_s": 30},
                          headers={"accept": "application/msgpack"})
                if r.status_code == 404 and b"superseded" in r.content:  # this robot's newer decode replaced it
                    self.superseded += 1
                    return
                if r.status_code != 503:
                    r.raise_for_status()
                    self.decoded += 1
                    return

    def zenoh_act(self) -> dict:
        return dict(self.zenoh.act(self.obs).timing_ms)

    def close(self) -> None:
        self.http.close()
        self.zenoh.close()


def stack_cpu_s(stack: ServerUnderTest) -> float:
    """CPU seconds (user + system) the stack's processes have used so far: read around each block, it
    says how much the stack computes while the in-process path runs (idle workers should not)."""
    import psutil

    from benchmarks.soak.server import tree

    total = 0.0
    for pid in [stack.launcher.pid, *tree(stack.launcher.pid)]:
        try:
            t = psutil.Process(pid).cpu_times()
            total += t.user + t.system
        except psutil.Error:  # a child that exited between listing and reading
            pass
    return total


def robots_at_once(url: str, body: bytes, robots: int, calls: int) -> dict:
    lat: list[float] = []
    lock = threading.Lock()
    go = threading.Barrier(robots)

    def robot() -> None:
        with httpx.Client(timeout=120) as c:
            go.wait()
            for _ in range(calls):
                t = time.perf_counter()
                c.post(f"{url}/act", content=body, headers=HEADERS).raise_for_status()
                with lock:
                    lat.append((time.perf_counter() - t) * 1e3)

    threads = [threading.Thread(target=robot) for _ in range(robots)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return {"robots": robots, "calls": len(lat), "calls_per_s": round(len(lat) / wall, 2), **_row(lat)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.latency", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--runtime", default="default", help="geact_server/runtime.py: eager, default, compiled, ...")
    ap.add_argument("--threads", type=int, default=2, help="torch threads in process")
    ap.add_argument("--worker-threads", default="1", help="`geact serve --torch-threads`: N or kind=N,... (default 1)")
    ap.add_argument("--replicas", default="", help="`geact serve --replicas`, e.g. svp=2 (default one worker per kind)")
    ap.add_argument("--calls", type=int, default=30, help="timed calls per path (after 3 warm-up calls)")
    ap.add_argument("--block", type=int, default=5)
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--out", default=None, help="also write the figures here (JSON)")
    a = ap.parse_args(argv)
    stack = ServerUnderTest(ServeSettings(preset=a.preset, runtime=a.runtime, replicas=parse_replicas(a.replicas),
                                          torch_threads=parse_threads(a.worker_threads)))
    times: dict[str, list[float]] = defaultdict(list)
    parts: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    busy: dict[str, list[float]] = defaultdict(list)  # the stack's CPU cores in use during each block
    # The in-process path once before the stack exists too: if it differs from the interleaved row, the
    # stack's processes (not the model) are what the in-process figure pays for.
    local = InProcess(a.preset, a.runtime, a.threads)
    alone = local.times(3 + a.calls)[3:]
    try:
        t = time.perf_counter()
        stack.start()
        stack.wait_ready()
        ready_s = round(time.perf_counter() - t, 1)  # launch to /readyz: model loads and every worker's warm-up
        paths = Paths(local, stack)
        calls = {"in process": paths.inprocess, "POST /act": paths.act, "Zenoh": paths.zenoh_act,
                 "POST /act + future": paths.act_future}
        t = time.perf_counter()
        first_parts = paths.act()  # the stack's first request: the workers warmed up before declaring themselves live
        first = round((time.perf_counter() - t) * 1e3, 1)
        for fn in calls.values():
            for _ in range(3):
                fn()
            paths.settle()
        done = 0
        while done < a.calls:
            n = min(a.block, a.calls - done)
            for name, fn in calls.items():
                cpu0, wall0 = stack_cpu_s(stack), time.perf_counter()
                for _ in range(n):
                    t = time.perf_counter()
                    timing = fn()
                    times[name].append((time.perf_counter() - t) * 1e3)
                    for k, v in timing.items():
                        parts[name][k].append(float(v))
                paths.settle()
                busy[name].append((stack_cpu_s(stack) - cpu0) / (time.perf_counter() - wall0))
            done += n
            print(f"latency: {done}/{a.calls} calls per path", file=sys.stderr, flush=True)
        one = robots_at_once(stack.url, paths.body, 1, a.calls)
        many = robots_at_once(stack.url, paths.body, a.robots, max(2, a.calls // 2))
        decoded, superseded = paths.decoded, paths.superseded
        paths.close()
    finally:
        stack.stop()
    rows = {"in process, before the stack started": {**_row(alone), "stack_cores": 0.0},
            **{k: {**_row(v), "stack_cores": round(statistics.median(busy[k]), 2)} for k, v in times.items()}}
    print(f"\n{a.preset} preset, runtime {a.runtime}, {a.threads} torch threads in process, per worker "
          f"{replicas_text(stack.serve.torch_threads)}, replicas {replicas_text(stack.serve.replicas)}\n")
    print("| path | p50 (ms) | p90 (ms) | stack's CPU cores busy (median over blocks) |\n|---|---:|---:|---:|")
    for k, r in rows.items():
        print(f"| {k} | {r['p50_ms']} | {r['p90_ms']} | {r['stack_cores']} |")
    keys = sorted({k for v in parts.values() for k in v if k != "total"})
    print("\nmedian timing_ms of the served replies (compute per stage; .queue: waiting for the worker; "
          ".hop: Zenoh + serialization)\n")
    print("| part | " + " | ".join(k for k in parts) + " |\n|---|" + "---:|" * len(parts))
    for k in keys:
        cells = [f"{statistics.median(parts[p][k]):.1f}" if parts[p].get(k) else "-" for p in parts]
        print(f"| {k} | " + " | ".join(cells) + " |")
    print(f"\n| robots at once | calls/s | p50 (ms) | p90 (ms) |\n|---:|---:|---:|---:|\n"
          f"| 1 | {one['calls_per_s']} | {one['p50_ms']} | {one['p90_ms']} |\n"
          f"| {a.robots} | {many['calls_per_s']} | {many['p50_ms']} | {many['p90_ms']} |")
    print(f"\nPOST /act + future: {decoded} chunks' frames decoded, {superseded} superseded by the robot's newer "
          "chunk before their decode started")
    print(f"the stack answered /readyz {ready_s} s after launch (model loads and warm-ups)")
    print(f"the stack's first POST /act after /readyz: {first} ms (steady p50 {rows['POST /act']['p50_ms']} ms); "
          "its timing_ms against the steady medians: " + ", ".join(
              f"{k} {v:.0f} ({statistics.median(parts['POST /act'][k]):.0f})" for k, v in first_parts.items()
              if parts["POST /act"].get(k)))
    base = rows["in process"]["p50_ms"]
    ratios = {"POST /act / in process": rows["POST /act"]["p50_ms"] / base,
              "Zenoh / in process": rows["Zenoh"]["p50_ms"] / base,
              "futures on / off (POST /act)": rows["POST /act + future"]["p50_ms"] / rows["POST /act"]["p50_ms"],
              f"{a.robots} robots / 1 robot throughput": many["calls_per_s"] / one["calls_per_s"]}
    print("\n" + "; ".join(f"{k} {v:.2f}x" for k, v in ratios.items()))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"args": vars(a), "paths": rows, "robots": [one, many], "first_ms": first,
                                           "first_timing_ms": first_parts, "ready_s": ready_s,
                                           "futures": {"decoded": decoded, "superseded": superseded},
                                           "ratios": {k: round(v, 3) for k, v in ratios.items()},
                                           "parts": {p: {k: round(statistics.median(v), 2) for k, v in d.items()}
                                                     for p, d in parts.items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
