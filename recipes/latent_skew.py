"""`python -m recipes.latent_skew`: how far the latents a model is trained on are from those it serves.

A recording keeps its camera frames as H.264 video (the LeRobot v3 layout), so the latents of every
training sample come from decoded, lossy frames; the served path (and the oracle gates) encode raw
renders. For each recorded episode this re-creates its first frame (the reset state of the task's
scene at that episode's seed, rendered fresh), encodes both with the checkpoint's CoAE and prints,
per view, the PSNR of the decoded frame against the fresh render, the distance between their latents
(the skew) and, for scale, the distance between the recording's latents at frame 0 and frame 13 (the
first dense future frame of eq. 6: the motion the IDM has to read).

    python -m recipes.latent_skew --checkpoint checkpoints/sim --data runs/data/pick-red-cube-left:1000000 \
        --episodes 4
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from geact_server.data.source import open_source
from geact_server.policy import Policy
from recipes.reach_weights import episodes_of
from robot_client.sim.env import VIEWS, SimEnv
from robot_client.tasks import get_task

STEP = 13  # the first dense future frame (eq. 6 with H = 52, 4 dense frames)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def episode_rows(policy: Policy, source, task: str, episode: int, seed: int) -> list[dict]:
    env = SimEnv(get_task(task).episode(seed).scene, render=True)
    try:
        raw = env.render()
    finally:
        env.close()
    recorded = {v: source.frames(episode, v, [0, STEP]) for v in VIEWS}  # uint8 [2, H, W, 3]
    with torch.no_grad():
        z_raw = policy.encode(torch.from_numpy(np.stack([raw[v] for v in VIEWS])[None]))[0, :, 0]
        z_rec = policy.encode(torch.from_numpy(np.stack([recorded[v][0] for v in VIEWS])[None]))[0, :, 0]
        z_next = policy.encode(torch.from_numpy(np.stack([recorded[v][1] for v in VIEWS])[None]))[0, :, 0]
    return [{"episode": episode, "view": v, "psnr": psnr(recorded[v][0], raw[v]),
             "skew": float((z_raw[i] - z_rec[i]).norm()), "motion": float((z_next[i] - z_rec[i]).norm()),
             "norm": float(z_rec[i].norm())} for i, v in enumerate(VIEWS)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m recipes.latent_skew", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True, metavar="DIR[:FIRST_SEED]",
                    help="one recording of one task; its seeds from meta/recording.json, else FIRST_SEED + episode "
                         "(recipes.reach_weights reads it the same way)")
    ap.add_argument("--episodes", type=int, default=4)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    folder, task, seeds = episodes_of(a.data)
    policy = Policy.from_checkpoint(a.checkpoint, components=("coae",)).eval()
    source = open_source(folder, "aloha")
    rows = [r for e in range(min(a.episodes, len(seeds))) for r in episode_rows(policy, source, task, e, seeds[e])]
    print("| episode | view | PSNR recorded vs fresh (dB) | latent skew | latent motion, 13 frames | latent norm |\n"
          "|---:|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['episode']} | {r['view']} | {r['psnr']:.1f} | {r['skew']:.2f} | {r['motion']:.2f} | "
              f"{r['norm']:.1f} |")
    for v in VIEWS:
        mine = [r for r in rows if r["view"] == v]
        print(f"{v}: skew / motion median {np.median([r['skew'] / max(r['motion'], 1e-9) for r in mine]):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
