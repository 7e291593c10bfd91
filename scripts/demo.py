"""`make demo`: start the GE-Act stack on loopback and drive the simulated ALOHA robot against it.

1. Serves the checkpoint that ships with the repository (checkpoints/sim, trained by
   `geact recipe sim`; docs/recipe.md), or, when there is none, the `small` preset with RANDOM
   weights, and says which (random weights move the arms meaninglessly).
2. Starts the gateway and the grounding / SVP / IDM workers as separate processes over Zenoh on
   free loopback ports, waits for /readyz.
3. Runs `robot_client simulate --policy remote` for one episode on a seed no demonstration used,
   asking for the predicted future frames, prints whether the robot picked the red cube, and writes
   out/demo.mp4 (the three views, the model's imagined frames beneath).
4. Stops every process, whatever happened.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

TASK = "pick-red-cube-left"
SEED = 0  # evaluation seeds are < RECORD_SEED_BASE (robot_client/seeds.py): never a training scene


def main() -> int:
    from geact_server.checkpoint import shipped_checkpoint
    from services.launcher import Stack, loopback_settings

    ckpt = shipped_checkpoint()
    if ckpt:
        print(f"[demo] serving checkpoint {ckpt}")
    else:
        print("[demo] no checkpoint under ./checkpoints: serving the `small` preset with RANDOM weights "
              "(the arms will move meaninglessly; train one with `geact train ...` to see behaviour)")
    settings = loopback_settings(preset=None if ckpt else "small", checkpoint=str(ckpt) if ckpt else None)
    stack = Stack(settings)
    stop = threading.Event()
    out = Path("out")
    out.mkdir(exist_ok=True)
    try:
        stack.start()
        print(f"[demo] starting gateway + grounding/svp/idm workers; waiting for {stack.url}/readyz ...", flush=True)
        if not stack.wait_ready(stop):
            print("[demo] the stack did not become ready", file=sys.stderr)
            return 1
        print(f"[demo] stack ready at {stack.url}; driving the simulated robot on task {TASK!r}", flush=True)
        cmd = [sys.executable, "-m", "robot_client", "simulate", "--task", TASK, "--policy", "remote",
               "--server", stack.url, "--episodes", "1", "--seed", str(SEED), "--future", "--video",
               str(out / "demo.mp4"), "--json"]
        run = subprocess.run(cmd, env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")),
                             stdout=subprocess.PIPE, text=True)
        lines = [line for line in run.stdout.splitlines() if line.startswith("{")]
        if lines:
            ep = json.loads(lines[-1])["per_episode"][0]
            verdict = "picked the red cube" if ep["success"] else "did NOT pick the red cube"
            print(f"[demo] {TASK} seed {SEED}: the robot {verdict} ({ep['steps']} steps, "
                  f"touched the right object only: {ep['follow']})")
        print(f"[demo] video with predicted frames: {out / 'demo.mp4'}")
        return run.returncode
    finally:
        stack.stop()
        print("[demo] stack stopped")


if __name__ == "__main__":
    sys.exit(main())
