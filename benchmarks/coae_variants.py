"""CoAE training cost and reconstruction, side by side: the `small` layout (pixel-unshuffle stem,
7 stages at full resolution) against the `sim` layout (8x8 space-to-depth, 4 stages), with and
without the adversarial term (issue: "make the sim CoAE cheap to train ... measure each choice").

Every variant trains on the same real frames of a recorded dataset with the phase's own loss
(`CoAEPhase`: MSE, plus the PatchGAN hinge term when adversarial). Step times are taken in
interleaved rounds (A B C A B C ...) so machine noise hits all variants alike; with `--seconds T`
each variant then trains for T seconds of wall time and is scored by PSNR on held-out frames, and
`--png` writes the held-out frames above each variant's reconstruction.

    python benchmarks/coae_variants.py --data runs/sim/data/pick-red-cube-left --rounds 3 --seconds 120 \
        --png out/coae_variants.png
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

VARIANTS = {"small": ("small", 0.0), "sim": ("sim", 0.0), "sim+adv": ("sim", 0.1)}


def frames_of(data: str, n: int, seed: int) -> torch.Tensor:
    """n uint8 frames [n, V, 1, H, W, 3] drawn from the dataset's coae samples."""
    from geact_server.data import TrainingData, open_sources
    from geact_server.normalization import NormStats
    from geact_server.schedule import ScheduleConfig

    sources = open_sources([data], None)
    td = TrainingData(sources, "coae", ScheduleConfig(), {"aloha": NormStats.identity()}, ("aloha",), seed=seed)
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(td), size=n, replace=False)
    return torch.stack([td[(int(r), 0)]["frames"] for r in rows])


def build(variant: str):
    from geact_server.policy import Policy
    from geact_server.training.phases import CoAEPhase

    preset, adv = VARIANTS[variant]
    torch.manual_seed(0)
    policy = Policy.from_preset(preset, components=("coae",))
    phase = CoAEPhase(policy, adv_weight=adv, disc_channels=min(32, policy.cfg.coae.block_out_channels[1] * 2))
    opts = {k: torch.optim.AdamW(ps, lr=5e-4) for k, ps in phase.param_groups().items()}
    return policy, phase, opts


def step(phase, opts, batch: torch.Tensor) -> float:
    from contextlib import nullcontext

    t0 = time.perf_counter()
    for o in opts.values():
        o.zero_grad(set_to_none=True)
    phase.backward({"frames": batch}, nullcontext)
    for o in opts.values():
        o.step()
    return time.perf_counter() - t0


@torch.no_grad()
def psnr(policy, frames: torch.Tensor) -> tuple[float, torch.Tensor]:
    coae = policy.coae.eval()
    imgs = coae.frames_to_images(frames.reshape(-1, *frames.shape[-3:]))
    rec = coae(imgs)[0].clamp(-1, 1)
    coae.train()
    mse = ((rec - imgs) / 2).pow(2).mean(dim=(1, 2, 3))  # on [0, 1] pixels
    return float((10 * torch.log10(1.0 / mse)).mean()), coae.images_to_frames(rec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a dataset recorded by `robot_client record`")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--batch", type=int, default=8, help="samples per step (3 views each)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (one step per variant each)")
    ap.add_argument("--seconds", type=float, default=0.0, help="then train each variant this long and score PSNR")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--png", default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    names = a.variants.split(",")
    train_frames = frames_of(a.data, 64, seed=0)
    held = frames_of(a.data, 4, seed=1)
    built = {n: build(n) for n in names}
    batch = train_frames[: a.batch]
    for n in names:  # warm-up step (allocations, first-call overheads) outside the timing
        step(built[n][1], built[n][2], batch)
    times = {n: [] for n in names}
    for _ in range(a.rounds):
        for n in names:
            times[n].append(step(built[n][1], built[n][2], batch))
    out = {}
    for n in names:
        med = statistics.median(times[n])
        out[n] = {"params_M": round(built[n][0].coae.num_params() / 1e6, 2), "step_s": round(med, 3),
                  "samples_per_s": round(a.batch / med, 2)}
    base = out[names[0]]["samples_per_s"]
    for n in names:
        out[n]["speedup_vs_" + names[0]] = round(out[n]["samples_per_s"] / base, 2)
    recon = {}
    if a.seconds > 0:
        for n in names:
            policy, phase, opts = built[n]
            t_end, k = time.monotonic() + a.seconds, 0
            while time.monotonic() < t_end:
                i = (k * a.batch) % len(train_frames)
                step(phase, opts, train_frames[i:i + a.batch])
                k += 1
            out[n]["train_steps"] = k + 1 + a.rounds
            out[n]["heldout_psnr_db"], recon[n] = (round(v, 2) if isinstance(v, float) else v
                                                   for v in psnr(policy, held))
    if a.png and recon:
        from PIL import Image

        top = held.reshape(-1, *held.shape[-3:]).numpy()
        rows = [np.concatenate(list(top[::3]), axis=1)] + [np.concatenate(list(recon[n].numpy()[::3]), axis=1)
                                                           for n in names]
        Image.fromarray(np.concatenate(rows, axis=0)).save(a.png)
        out["png_rows"] = ["held-out"] + names
    if a.json:
        print(json.dumps(out))
        return
    for n in names:
        print(n, json.dumps(out[n]))


if __name__ == "__main__":
    main()
