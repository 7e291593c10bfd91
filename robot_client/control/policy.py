"""Policies the loop can drive: the scripted expert (privileged sim state) and a remote server.

Both return a geact_proto ActionChunk, so the loop validates and executes them the same way.
"""

from __future__ import annotations

import time
from typing import Callable, Optional, Protocol

import numpy as np

from geact_proto import DENSE_ACTIONS, EXECUTE_N, SPARSE_ACTIONS, ActionChunk, Observation

from robot_client.experts import make_expert
from robot_client.sim.env import SimEnv
from robot_client.tasks.base import Goal


class PolicyGaveUp(RuntimeError):
    """The policy cannot act in this state at all (the expert has no plan): end the episode."""


class Policy(Protocol):
    name: str
    remote: bool  # True: act() may run in a worker thread (it never touches the sim)

    def act(self, obs: Observation) -> ActionChunk: ...


class ScriptedPolicy:
    """The family's expert behind the policy interface.

    It maps the observation's instruction to a goal with `resolve` (given by the episode or the
    stress scenario), so an instruction change mid-episode makes it re-plan from the current
    state, exactly the behaviour the stress tests ask of a model.
    """

    name = "scripted"
    remote = False

    def __init__(self, env: SimEnv, resolve: Callable[[str], Goal], seed: int = 0, execute_n: int = EXECUTE_N):
        self.env, self.resolve, self.execute_n = env, resolve, execute_n
        self.rng = np.random.default_rng(seed)
        self.goal: Optional[Goal] = None
        self.expert = None
        self.traj: np.ndarray | None = None
        self.t0 = 0  # env step at which traj[0] is due

    def act(self, obs: Observation) -> ActionChunk:
        start = time.perf_counter()
        goal = self.resolve(obs.instruction)
        if goal != self.goal:
            self.goal, self.expert = goal, make_expert(goal, self.rng)
            self._plan()
        i = self.env.steps - self.t0
        # Plan the next stage as soon as this one's remaining rows would not fill the chunk.
        if not self.expert.done and i + self.execute_n >= len(self.traj):
            self._plan()
            i = 0
        rows = np.arange(i, i + DENSE_ACTIONS + 13 * SPARSE_ACTIONS)
        ahead = self.traj[np.minimum(rows, len(self.traj) - 1)]
        ms = (time.perf_counter() - start) * 1e3
        return ActionChunk(actions=ahead[:DENSE_ACTIONS], sparse_actions=ahead[DENSE_ACTIONS + 12::13][:SPARSE_ACTIONS],
                           execute_n=self.execute_n, timing_ms={"plan": ms, "total": ms}, model="scripted-expert",
                           robot_id=obs.robot_id)

    def _plan(self) -> None:
        from robot_client.experts.plan import PlanError
        try:
            self.traj = self.expert.plan(self.env)
        except PlanError as e:
            raise PolicyGaveUp(f"scripted expert has no plan: {e}") from None
        self.t0 = self.env.steps


class RemotePolicy:
    """A GE-Act server behind geact_proto's HttpPolicyClient."""

    name = "remote"
    remote = True

    def __init__(self, client, *, return_future: bool = False):
        self.client, self.return_future = client, return_future

    def act(self, obs: Observation) -> ActionChunk:
        return self.client.act(obs, return_future=self.return_future)
