"""`python -m recipes.ablations --out runs/sim --arms action-only,kaso,e2e-pt,e2e`: the paper's two
claims on the recipe's own data and protocol (docs/results.md).

- action-only: "does the planner pay?" The same IDM, same data, same steps and learning rate as the
  recipe's idm run, but it never sees the predicted future (IDMConfig.sees_future = False: the
  future latents are zeros), served with the same SVP and evaluated the same way.
- kaso, e2e-pt, e2e: co-training from the same pretrained SVP + IDM (<out>/pretrained), equal steps.

Each arm lands in <out>/ablations/<arm>/ (run, checkpoint, eval/) and <out>/ablations/summary.json.
Needs a finished recipe run in --out (its data, coae, svp, idm and pretrained steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from pathlib import Path

from recipes.config import RECIPES
from recipes.run import Bars, RecipeRun

ARMS = ("action-only", "kaso", "e2e-pt", "e2e")


def action_only_init(out: Path) -> Path:
    """The coae checkpoint with the IDM switched to current-latents-only (its IDM is untrained)."""
    from geact_server.policy import Policy, _component

    p = Policy.from_checkpoint(out / "coae", components=("coae", "svp", "idm"))
    p.cfg = dataclasses.replace(p.cfg, name=p.cfg.name + "-action-only",
                                idm=dataclasses.replace(p.cfg.idm, sees_future=False))
    p.idm = _component("idm", p.cfg)
    dst = out / "ablations" / "action-only" / "init"
    return p.save(dst)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path, help="a finished `geact recipe` run folder")
    ap.add_argument("--recipe", default="sim")
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    arms = [x for x in a.arms.split(",") if x]
    bad = [x for x in arms if x not in ARMS]
    if bad:
        sys.exit(f"--arms: expected names from {list(ARMS)}, got {bad}")
    cfg = RECIPES.get(a.recipe)
    root = a.out / "ablations"
    runner = RecipeRun(cfg, root, data_root=a.out / "data")  # the recipe's recordings; logs in ablations/logs
    old = {s: signal.signal(s, runner.on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    bar = Bars(cfg, True, {})
    summary_file = root / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
    from recipes.checkpoints import export, merge
    from recipes.evaluate import evaluate

    try:
        for arm in arms:
            arm_dir = root / arm
            if arm in summary:
                continue
            bar.start(arm)
            if arm == "action-only":
                init = action_only_init(a.out) if not (arm_dir / "init").is_dir() else arm_dir / "init"
                argv = runner.train_argv("idm", cfg.idm, init, cache=a.out / "cache", out=arm_dir / "idm")
                runner.wait([runner.spawn(f"{arm}-idm", argv, threads=2)], bar)
                merge(a.out / "svp", arm_dir / "idm", arm_dir / "pretrained")
                run = arm_dir / "pretrained"
            else:
                argv = runner.train_argv("cotrain", cfg.cotrain, a.out / "pretrained", cache=a.out / "cache",
                                         out=arm_dir / "cotrain", variant=arm)
                runner.wait([runner.spawn(f"{arm}-cotrain", argv, threads=2)], bar)
                run = arm_dir / "cotrain"
            export(run, arm_dir / "checkpoint")
            rc = evaluate(str(arm_dir / "checkpoint"), cfg.eval_suite, a.episodes, a.seed, str(arm_dir / "eval"))
            if rc not in (0, 2):
                raise RuntimeError(f"{arm}: evaluation failed (exit {rc})")
            res = json.loads((arm_dir / "eval" / "results.json").read_text())
            summary[arm] = {"macro": res["macro"], "tasks": {r["name"]: {k: r[k] for k in
                            ("n", "successes", "success_rate", "wilson95", "follow_score")} for r in res["tasks"]}}
            summary_file.write_text(json.dumps(summary, indent=2))
            bar.finish(arm)
    finally:
        bar.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
