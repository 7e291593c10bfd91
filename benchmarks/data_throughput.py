"""Training-data samples/s per phase, before and after the two data fixes, side by side in one run.

Before: the latent cache kept at most 64 episodes in memory (it dropped all of them at the 65th, so a
corpus of more episodes reloaded most samples from disk), and phases svp/cotrain decoded an H.264 head
frame per sample even for a text-only VLM that never reads it. After: every loaded episode stays
(an epoch reads each file once), and no head frame is decoded when the VLM does not see images.

The two configurations alternate in rounds over the same sample keys, so machine drift hits both;
the ratio after/before is printed last. Each round starts from cold in-memory state.

    python -m benchmarks.data_throughput --data runs/data/pick-* --cache runs/cache \\
        --checkpoint checkpoints/sim --samples 400 --rounds 3
"""

from __future__ import annotations

import argparse
import glob
import statistics
import time

import torch


def samples_per_s(data, keys) -> float:
    t = time.perf_counter()
    for k in keys:
        data[k]
    return len(keys) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="LeRobot folders (globs allowed)")
    ap.add_argument("--cache", required=True, help="a complete latent cache of this checkpoint's CoAE")
    ap.add_argument("--checkpoint", default="checkpoints/sim")
    ap.add_argument("--phases", default="idm,svp")
    ap.add_argument("--samples", type=int, default=400, help="samples read per configuration and round")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(1)
    from geact_server.data import LatentCache, ResumableSampler, SampleConfig, TrainingData, open_sources
    from geact_server.policy import Policy

    dirs = sorted({d for pat in a.data for d in glob.glob(pat)})
    sources = open_sources(dirs)
    policy = Policy.from_checkpoint(a.checkpoint, components=("coae", "vlm"))
    head = policy.vlm.sees_image
    print(f"{len(dirs)} sources, {sum(len(s.ds) for s in sources)} episodes; VLM sees images: {head}")
    configs = {"before": dict(max_loaded=64, head_frame=True), "after": dict(max_loaded=100_000, head_frame=head)}
    for phase in a.phases.split(","):
        rates = {name: [] for name in configs}
        for r in range(a.rounds):
            for name, c in configs.items():
                cache = LatentCache(a.cache, policy.coae, sources, max_loaded=c["max_loaded"])
                if not cache.is_complete():
                    raise SystemExit(f"--cache {a.cache}: not complete for these sources (build it first)")
                data = TrainingData(sources, phase, policy.cfg.schedule, policy.norm, policy.cfg.embodiments,
                                    cfg=SampleConfig(), latent_cache=cache, head_frame=c["head_frame"])
                sampler = ResumableSampler(len(data), a.samples, seed=r)
                rates[name].append(samples_per_s(data, sampler.batch(0)))
        med = {n: statistics.median(v) for n, v in rates.items()}
        for n, v in rates.items():
            print(f"{phase:8s} {n:7s} samples/s median {med[n]:8.1f}  rounds {[round(x, 1) for x in v]}")
        print(f"{phase:8s} after/before {med['after'] / med['before']:.2f}x")


if __name__ == "__main__":
    main()
