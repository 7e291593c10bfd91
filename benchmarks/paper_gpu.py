"""The `paper` preset's latency per stage and its memory on one CUDA GPU, bf16, eager and compiled.

    python -m benchmarks.paper_gpu --out out/paper_gpu.json          # where an accelerator is lent
    python -m benchmarks.paper_gpu --preset debug --device cpu --repeats 2 --runtime default   # smoke

The issue's goal is <= 60 ms per chunk on one H100-class GPU. Random weights of the real shapes
(Policy.from_preset built on the device: nothing is downloaded), cast to bf16, with bf16 autocast for
what the weights do not set. Each runtime (geact_server/runtime.py) gets its own Policy; rounds are
interleaved as in `geact bench --runtime`. Stages are timed with a device synchronize on both sides,
so each figure is that stage's own time (Policy.infer's timings are host-side and would blur them on
a GPU). Memory: what each policy leaves allocated once built and warmed up (weights, caches), and
the peak during the timed calls with every policy resident.
Prints a table and writes every figure, the device's name and torch's version to --out.

Never run on a GPU yet (none was lent to this work); the smoke run above passes on CPU. On a GPU,
Qwen3.5's linear-attention layers use transformers' reference PyTorch code unless
flash-linear-attention and causal-conv1d are installed (they are not in this project's
dependencies), so the grounding figure is an upper bound; the script prints transformers' warning.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from geact_proto import get_embodiment, percentiles

from geact_server.bench import synthetic_observation
from geact_server.policy import Policy

STAGES = ("grounding", "encode", "plan", "idm")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def build(preset: str, device: torch.device, runtime: str) -> tuple[Policy, float]:
    """-> (policy on `device` in bf16, seconds to build and compile)."""
    t0 = time.perf_counter()
    with torch.device(device):
        policy = Policy.from_preset(preset)
    policy.to(torch.bfloat16)
    policy.autocast_dtype = torch.bfloat16
    policy.set_runtime(runtime)
    policy.warm_up(batches=(1,))  # compiling happens here for `compiled`
    _sync(device)
    return policy, time.perf_counter() - t0


def one_chunk(policy: Policy, frames: torch.Tensor, state: torch.Tensor, instruction: str,
              embodiment: str, seed: int) -> dict[str, float]:
    """One observation through the four stages, each timed between two synchronizes (ms)."""
    device, out = policy.device, {}
    gen = torch.Generator(device=device).manual_seed(seed)

    def stage(name, fn, *args, **kw):
        _sync(device)
        t0 = time.perf_counter()
        result = fn(*args, **kw)
        _sync(device)
        out[name] = (time.perf_counter() - t0) * 1e3
        return result

    grounding = stage("grounding", policy.ground, frames[:, 0], [instruction])
    current = stage("encode", policy.encode, frames)
    future = stage("plan", policy.plan, current, grounding, generator=gen)
    stage("idm", policy.inverse_dynamics, current, future, state, [embodiment], generator=gen)
    out["total"] = sum(out[k] for k in STAGES)
    return out


def run(preset: str, device: torch.device, runtimes: list[str], repeats: int, burst: int = 5) -> dict:
    obs = synthetic_observation()
    spec = get_embodiment(obs.embodiment)
    frames = torch.from_numpy(np.ascontiguousarray(obs.stacked_images()))[None]
    policies, rows = {}, {}
    times: dict[str, dict[str, list[float]]] = {}
    for name in runtimes:
        before = _allocated(device)
        policy, build_s = build(preset, device, name)
        state = torch.zeros(1, policy.cfg.idm.action_dim)
        state[0, : spec.dof] = torch.from_numpy(obs.state)
        policies[name] = (policy, state)
        times[name] = {k: [] for k in (*STAGES, "total")}
        rows[name] = {"build_and_compile_s": round(build_s, 1),
                      "resident_gib": _gib(_allocated(device) - before) if device.type == "cuda" else None}
        print(f"{name}: built and warmed up in {build_s:.1f} s", flush=True)
    for name, (policy, state) in policies.items():  # one untimed chunk each: allocator, kernels
        one_chunk(policy, frames, state, obs.instruction, obs.embodiment, seed=0)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for r0 in range(0, repeats, burst):
        for name, (policy, state) in policies.items():
            for i in range(r0, min(r0 + burst, repeats)):
                for k, v in one_chunk(policy, frames, state, obs.instruction, obs.embodiment, seed=i).items():
                    times[name][k].append(v)
    base = float(np.median(times[runtimes[0]]["total"]))
    for name, row in rows.items():
        row["stages_ms"] = {k: percentiles(v, digits=2) for k, v in times[name].items()}
        row["vs_first"] = round(base / float(np.median(times[name]["total"])), 2)
    peak = _gib(torch.cuda.max_memory_allocated(device)) if device.type == "cuda" else None
    return {"preset": preset, "device": _device_name(device), "torch": torch.__version__, "dtype": "bf16",
            "repeats": repeats, "peak_allocated_gib_all_policies": peak, "runtimes": rows,
            "target_ms": 60.0}


def _allocated(device: torch.device) -> int:
    return torch.cuda.memory_allocated(device) if device.type == "cuda" else 0


def _gib(n: int) -> float:
    return round(n / 2**30, 2)


def _device_name(device: torch.device) -> str:
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--runtime", default="default,compiled", help="comma-separated (geact_server/runtime.py)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    a = ap.parse_args(argv)
    device = torch.device(a.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("paper_gpu: --device cuda, but torch sees no CUDA device (use --device cpu for a smoke run)")
    report = run(a.preset, device, [r for r in a.runtime.split(",") if r], a.repeats)
    print(f"{report['preset']} on {report['device']} (torch {report['torch']}, bf16, {a.repeats} chunks each; p50 ms)")
    header = "".join(f"{k:>11}" for k in (*STAGES, "total"))
    print(f"{'runtime':<14}{header}{'vs first':>10}{'resident GiB':>14}")
    for name, row in report["runtimes"].items():
        s = row["stages_ms"]
        print(f"{name:<14}" + "".join(f"{s[k]['p50']:>11}" for k in (*STAGES, "total"))
              + f"{row['vs_first']:>9}x{str(row['resident_gib']):>14}")
    peak = report["peak_allocated_gib_all_policies"]
    print(f"peak allocated during the timed calls (every policy resident): {peak} GiB")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
