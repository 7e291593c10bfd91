"""`python -m benchmarks.secure_bus`: what the secured bus costs and what it stops, in one run.

Starts two `geact serve` stacks side by side on loopback, the same preset, one open and one with
`--secure` (a fresh `geact certs` profile), and calls both back to back, interleaved in blocks so
machine drift hits both alike: `POST /act` (HTTP; the gateway's hops to the workers ride the bus) and
the Zenoh observation path (the robot itself on the bus). Prints each path's p50/p90 per stack and
the secured / open p50 ratio, then runs the attack table (benchmarks/secure_bus/attacks.py) against
the secured stack. Never while a training job runs: both stacks share the machine's cores.

    python -m benchmarks.secure_bus --preset small --calls 40 --out out/secure_bus.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import httpx

from geact_proto import percentiles
from geact_proto.client import HttpPolicyClient, ZenohPolicyClient

from benchmarks.secure_bus.attacks import markdown, observation, run_attacks
from benchmarks.soak.server import ServerUnderTest
from services.certs import CertsSettings, make_profile
from services.launcher import ServeSettings


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.secure_bus", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--calls", type=int, default=40, help="calls per path per stack (after 3 warm-up calls)")
    ap.add_argument("--block", type=int, default=5, help="calls in a row on one stack before switching")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    ap.add_argument("--out", default=None, help="also write the figures here (JSON)")
    a = ap.parse_args(argv)
    profile = make_profile(CertsSettings(out=tempfile.mkdtemp(prefix="geact-secure-bench-"), robots=("sim", "r2")))
    stacks = {"open": ServerUnderTest(ServeSettings(preset=a.preset, torch_threads=a.threads)),
              "secured": ServerUnderTest(ServeSettings(preset=a.preset, torch_threads=a.threads,
                                                       secure=profile["dir"]))}
    times: dict[tuple[str, str], list[float]] = {(s, p): [] for s in stacks for p in ("http", "zenoh")}
    try:
        for s in stacks.values():
            s.start()
        for s in stacks.values():
            s.wait_ready()
        clients = {
            ("open", "http"): HttpPolicyClient(stacks["open"].url, timeout=60.0, robot_id="sim"),
            ("secured", "http"): HttpPolicyClient(stacks["secured"].url, timeout=60.0, robot_id="sim"),
            ("open", "zenoh"): ZenohPolicyClient(stacks["open"].endpoint, timeout=60.0, robot_id="sim"),
            ("secured", "zenoh"): ZenohPolicyClient(stacks["secured"].endpoint, timeout=60.0, robot_id="sim",
                                                    secure=profile["dir"]),
        }
        obs = [observation("sim", i) for i in range(4)]
        for c in clients.values():  # warm-up: first calls pay allocation and caches
            for i in range(3):
                c.act(obs[i % 4])
        done = 0
        while done < a.calls:
            n = min(a.block, a.calls - done)
            for key, c in clients.items():
                for i in range(n):
                    t = time.perf_counter()
                    c.act(obs[(done + i) % 4])
                    times[key].append((time.perf_counter() - t) * 1e3)
            done += n
            print(f"secure_bus: {done}/{a.calls} calls per path and stack", file=sys.stderr, flush=True)
        for c in clients.values():
            if hasattr(c, "close"):
                c.close()
        sec = stacks["secured"]
        attacks = run_attacks(profile["dir"], sec.endpoint, lambda: httpx.get(f"{sec.url}/readyz", timeout=5).json())
    finally:
        for s in stacks.values():
            s.stop()
    rows = {f"{s} {p}": {"p50_ms": q["p50"], "p90_ms": q["p90"], "n": len(v)}
            for (s, p), v in times.items() for q in [percentiles(v, digits=1)]}
    ratios = {p: round(rows[f"secured {p}"]["p50_ms"] / rows[f"open {p}"]["p50_ms"], 3) for p in ("http", "zenoh")}
    print("\n| path | open p50 / p90 (ms) | secured p50 / p90 (ms) | secured / open p50 |\n|---|---:|---:|---:|")
    for p, label in (("http", "POST /act"), ("zenoh", "Zenoh observation path")):
        o, s = rows[f"open {p}"], rows[f"secured {p}"]
        print(f"| {label} | {o['p50_ms']} / {o['p90_ms']} | {s['p50_ms']} / {s['p90_ms']} | {ratios[p]:.3f}x |")
    print("\n" + markdown(attacks))
    accepted = sum(r.accepted for r in attacks)
    print(f"\nsecured / open p50: POST /act {ratios['http']:.3f}x, Zenoh {ratios['zenoh']:.3f}x; "
          f"{accepted} of {len(attacks)} attack cases let anything through")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"preset": a.preset, "calls": a.calls, "latency": rows, "ratio_p50": ratios,
                                           "attacks": [r.__dict__ for r in attacks]}, indent=1))
    return 0 if accepted == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
