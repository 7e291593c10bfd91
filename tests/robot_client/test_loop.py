"""Loop mechanics with an in-process fake remote policy: async blending, chunk gate."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from geact_proto import ActionChunk, ValidationFailure

from robot_client.control.loop import LoopConfig, SimLoop, check_chunk
from robot_client.sim.env import SimEnv
from robot_client.sim.robot import HOME
from robot_client.tasks import get_task


class CountingPolicy:
    """Chunk k holds HOME with the waist at 0.1*k: easy to see which chunk a step executed."""

    name, remote = "fake", True

    def __init__(self, bad_every: int = 0):
        self.k, self.bad_every, self.lock = 0, bad_every, threading.Lock()

    def act(self, obs):
        with self.lock:
            self.k += 1
            k = self.k
        q = HOME.copy()
        q[0] = 0.1 * k
        dof = 16 if self.bad_every and k % self.bad_every == 0 else 14
        rows = np.tile(np.resize(q, dof), (52, 1))
        return ActionChunk(actions=rows, sparse_actions=rows[:2], timing_ms={"total": 0.0}, model="fake")


def _run(policy, cfg: LoopConfig, steps: int = 100):
    ep = get_task("push-left").episode(0)
    env = SimEnv(ep.scene, render=False)
    waist = []
    loop = SimLoop(env, policy, lambda _: ep.goal, cfg, hook=lambda e, _: waist.append(float(e.last_action[0])))
    res = loop.run(ep, max_steps=steps)
    loop.close()
    return res, np.array(waist)


def test_async_blends_the_overlap():
    res, waist = _run(CountingPolicy(), LoopConfig(async_mode=True, realtime=False, blend_n=8))
    assert res.calls >= 3
    steps = np.diff(waist)
    # Switching from chunk k to k+1 (+0.1 rad) is spread over blend_n steps, never one jump.
    assert steps.max() < 0.1 / 8 + 1e-6
    assert np.all(steps >= -1e-9) and waist[-1] > waist[0]


def test_sync_switches_chunks_every_execute_n():
    res, waist = _run(CountingPolicy(), LoopConfig(execute_n=20), steps=60)
    assert res.calls == 3
    np.testing.assert_allclose(waist[:20], 0.1)
    np.testing.assert_allclose(waist[20:40], 0.2)


def test_wrong_shaped_chunks_are_skipped():
    res, waist = _run(CountingPolicy(bad_every=2), LoopConfig(execute_n=10, hold_steps=3), steps=40)
    assert res.rejected_chunks >= 2
    # Chunks 2, 4, ... were 16-dof: their waist value never reached the arm.
    assert not np.any(np.isclose(waist, 0.2)) and not np.any(np.isclose(waist, 0.4))


def test_check_chunk_refuses_nan():
    rows = np.tile(HOME, (52, 1))
    rows[3, 2] = np.nan
    with pytest.raises(ValidationFailure, match="finite"):
        check_chunk(ActionChunk(actions=rows, sparse_actions=rows[:2], timing_ms={"total": 0.0}, model="x"))
