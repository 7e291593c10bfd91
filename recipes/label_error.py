"""`python -m recipes.label_error`: how far a checkpoint's IDM is from expert labels it was given.

Reads a folder of pre-encoded IDM samples (`recipes.oracle --dagger DIR`: the current + true-future
latents, proprio and the replanning expert's actions at each visited state) and runs the checkpoint's
IDM on each at its served settings (idm_steps, zero noise when the checkpoint serves with noise 0), then
prints the mean absolute error over the executed rows (0 .. execute_n - 1), in radians, per task and
per kind of state: the episode's first call (the home pose every demonstration starts from) and the
later ones (states the driving policy's own errors led to), split into the picking arm, the idle arm
and the grippers. It tells a label that disagrees with the demonstrations (large error at the first
call) from a state the IDM has not learnt (large error later only).

    python -m recipes.label_error --checkpoint runs/e9-export --samples runs/dagger2
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open

from geact_proto import EXECUTE_N, get_embodiment

from geact_server.data.cache import coae_hash
from geact_server.data.latent_samples import LatentSamples
from geact_server.objectives.action_flow import sample_actions
from geact_server.policy import Policy

LEFT, RIGHT = list(range(0, 6)), list(range(7, 13))  # aloha: 6 arm joints + gripper per side
GRIPPERS = [6, 13]


def shard_tasks(root: Path) -> list[tuple[str, int]]:
    """(task, rows) per shard in the order LatentSamples reads them (each shard is one episode)."""
    meta = json.loads((root / "meta.json").read_text())
    out = []
    for shard in sorted(meta["shards"]):
        with safe_open(str(root / f"{shard}.safetensors"), "pt") as f:
            out.append((f.metadata()["episode"].split(":")[0], int(meta["shards"][shard])))
    return out


def errors(policy: Policy, samples: LatentSamples, row: int, rows: int) -> np.ndarray:
    """|IDM chunk - label| [rows, dof] in raw units (radians; grippers in their own units)."""
    it = samples[(row, row)]
    cfg = policy.cfg
    lat = it["latents"][None]
    noise = torch.randn(1, cfg.idm.action_tokens, cfg.idm.action_dim, generator=torch.Generator().manual_seed(row))
    with torch.no_grad():
        ctx = policy.idm.visual_context(lat[:, :, :1], lat[:, :, 1:])
        a = sample_actions(policy.idm, it["state"][None], it["embodiment"][None], ctx, steps=cfg.idm_steps,
                           noise=noise * cfg.idm_noise)[0]
    dof = get_embodiment(samples.embodiment).dof
    std = policy.norm[samples.embodiment].action_std[:dof]
    return ((a[:rows, :dof] - it["actions"][:rows, :dof]) * std).abs().numpy()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m recipes.label_error", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="checkpoint or training-run folder")
    ap.add_argument("--samples", required=True, help="a `recipes.oracle --dagger` folder")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    policy = Policy.from_checkpoint(a.checkpoint).eval()
    root = Path(a.samples)
    samples = LatentSamples([root], policy.norm, policy.cfg.embodiments, coae_hash(policy.coae),
                            action_dim=policy.cfg.idm.action_dim)
    if samples.embodiment != "aloha":
        print(f"recipes.label_error: the arm split is aloha's, got {samples.embodiment!r}", file=sys.stderr)
        return 2
    groups: dict[tuple[str, str], list[np.ndarray]] = {}
    row = 0
    for task, n in shard_tasks(root):
        for k in range(n):
            groups.setdefault((task, "first" if k == 0 else "later"), []).append(errors(policy, samples, row + k,
                                                                                        EXECUTE_N))
        row += n
    print("| task | calls | n | picking arm (rad) | idle arm (rad) | grippers |\n|---|---|---:|---:|---:|---:|")
    for (task, kind), errs in sorted(groups.items()):
        e = np.stack(errs)  # [n, rows, dof]
        pick, idle = (RIGHT, LEFT) if task.endswith("right") else (LEFT, RIGHT)
        print(f"| {task} | {kind} | {len(errs)} | {e[:, :, pick].mean():.4f} | {e[:, :, idle].mean():.4f} | "
              f"{e[:, :, GRIPPERS].mean():.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
