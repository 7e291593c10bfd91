"""`python -m recipes.evaluate`: serve a checkpoint with `geact serve`'s stack on free loopback ports
and run `robot_client eval` against it, so a recipe's numbers come through the served path."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading


def evaluate(checkpoint: str, suite: str, episodes: int, seed: int, out: str, tasks: list[str] = ()) -> int:
    from services.launcher import Stack, loopback_settings

    stack = Stack(loopback_settings(checkpoint=checkpoint))
    try:
        stack.start()
        if not stack.wait_ready(threading.Event()):
            print("the stack did not become ready", file=sys.stderr)
            return 1
        cmd = [sys.executable, "-m", "robot_client", "eval", "--suite", suite, "--server", stack.url,
               "--episodes", str(episodes), "--seed", str(seed), "--out", out]
        for t in tasks:
            cmd += ["--task", t]
        return subprocess.run(cmd, env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))).returncode
    finally:
        stack.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--suite", default="pick")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--task", action="append", default=[])
    a = ap.parse_args()
    rc = evaluate(a.checkpoint, a.suite, a.episodes, a.seed, a.out, a.task)
    # exit 2 = some episodes ended with an error (robot_client eval's convention): the results
    # are written and count those episodes as failures, which is what a recipe should report.
    sys.exit(0 if rc in (0, 2) else rc)


if __name__ == "__main__":
    main()
