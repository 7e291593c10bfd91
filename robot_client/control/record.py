"""`robot_client record`: scripted-expert demonstrations written in the LeRobot v3 layout.

The writer is geact_proto.dataset's, the same one training reads, so a recorded folder is a
training set as it stands. Each row pairs the frames and proprio seen at step t with the
joint-position target executed at step t; the instruction is the step caption of the whole span.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geact_proto import CONTROL_HZ, DENSE_ACTIONS, IMAGE_SIZE, SPARSE_ACTIONS, get_embodiment
from geact_proto.dataset import Episode as DatasetEpisode
from geact_proto.dataset import LeRobotWriter, Segment

from robot_client.control.loop import LoopConfig, SimLoop
from robot_client.control.policy import ScriptedPolicy
from robot_client.sim.env import VIEWS, SimEnv
from robot_client.tasks import OOD, get_task


@dataclass
class _Recorder:
    """Step hook: after each env step, store the executed action and the next observation."""

    frames: dict[str, list] = field(default_factory=lambda: {v: [] for v in VIEWS})
    state: list = field(default_factory=list)
    action: list = field(default_factory=list)

    def observe(self, env: SimEnv) -> None:
        for v, img in env.render().items():
            self.frames[v].append(img)
        self.state.append(env.state().astype(np.float32))

    def __call__(self, env: SimEnv, instruction: str):
        self.action.append(np.asarray(env.last_action, dtype=np.float32))
        self.observe(env)
        return None  # never switches the instruction

    def episode(self, instruction: str) -> DatasetEpisode:
        t = len(self.action)  # the observation after the last action has no action: drop it
        return DatasetEpisode(frames={v: np.stack(f[:t]) for v, f in self.frames.items()},
                              state=np.stack(self.state[:t]), action=np.stack(self.action),
                              segments=[Segment(0, t, instruction)])


# After success the arm holds still for one whole action chunk (52 dense + 2 sparse frames), so
# every state of a demonstration, the last ones included, starts a training sample with a full
# eq. 6 horizon (samples need f0 + H + N_s frames), and the policy learns to hold once done
# instead of being asked about states it never saw.
HOLD_AFTER = DENSE_ACTIONS + SPARSE_ACTIONS


def record(task: str, episodes: int, out: str | Path, seed: int = 0, ood: OOD = OOD(),
           only_success: bool = True, lossless: bool = False, progress=None, hold_after: int = HOLD_AFTER) -> dict:
    spec = get_embodiment("aloha")
    kept, tried = [], 0
    with LeRobotWriter(out, fps=CONTROL_HZ, views=VIEWS, image_size=IMAGE_SIZE, state_names=list(spec.joint_names),
                       action_names=list(spec.joint_names), robot_type="aloha", lossless=lossless) as writer:
        s = seed
        while len(kept) < episodes and tried < 3 * episodes:
            ep = get_task(task).episode(s, ood)
            env = SimEnv(ep.scene, render=True)
            rec = _Recorder()
            rec.observe(env)
            loop = SimLoop(env, ScriptedPolicy(env, lambda _i, g=ep.goal: g, seed=s), lambda _i, g=ep.goal: g,
                           LoopConfig(), hook=rec)
            try:
                res = loop.run(ep)
                if res.success or not only_success:
                    hold = env.last_action.copy()
                    for _ in range(hold_after):
                        env.step(hold)
                        rec(env, ep.instruction)
            finally:
                loop.close()
                env.close()
            tried += 1
            if (res.success or not only_success) and len(rec.action) > 0:
                writer.add_episode(rec.episode(ep.instruction))
                kept.append({"seed": s, "steps": len(rec.action), "success": bool(res.success)})
                if progress:
                    progress()
            s += 1
    return {"task": task, "out": str(out), "episodes": kept, "attempts": tried}
