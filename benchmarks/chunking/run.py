"""The matrix: execution modes x inference delays x pick episodes, for the model and the expert."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from geact_proto import DEFAULT_MAX_GUIDANCE, JACOBIANS, ActionChunk, Observation

from benchmarks.chunking.metrics import arm_joints, mean_jerk, switch_steps
from robot_client.control.execution import EXECUTIONS
from robot_client.control.expert_policy import ExpertPolicy
from robot_client.control.loop import LoopConfig, SimLoop
from robot_client.control.policy import RemotePolicy
from robot_client.eval.suites import select, suite_cases
from robot_client.seeds import eval_seeds
from robot_client.sim.env import SimEnv
from robot_client.sim.scene import CONTROL_DT
from robot_client.tasks import get_task

DELAYS = (0, 3, 6, 10)


@dataclass(frozen=True)
class MatrixSettings:
    checkpoint: str | None = None  # None: `preset` with random weights (live heads), for smoke runs
    preset: str = "debug"
    server: str | None = None  # a gateway URL instead of the in-process model
    episodes: int = 3
    seed: int = 0
    tasks: tuple[str, ...] = ()  # of the pick suite; empty: all of them
    executions: tuple[str, ...] = EXECUTIONS
    delays: tuple[int, ...] = DELAYS
    max_guidance: float = DEFAULT_MAX_GUIDANCE
    rtc_jacobians: tuple[str, ...] = JACOBIANS  # the model's rtc runs once per value (rows rtc-identity, rtc-vjp)
    max_steps: int | None = None  # cut every episode short (smoke runs); None: each task's own limit
    expert: bool = True  # also run the re-planning scripted expert, the reference
    torch_threads: int = 1

    def __post_init__(self) -> None:
        unknown = [e for e in self.executions if e not in EXECUTIONS]
        if unknown:
            raise ValueError(f"--executions: expected some of {list(EXECUTIONS)}, got {unknown}")
        if not self.rtc_jacobians or any(j not in JACOBIANS for j in self.rtc_jacobians):
            raise ValueError(f"--rtc-jacobian: expected some of {list(JACOBIANS)}, got {list(self.rtc_jacobians)}")
        if any(not 0 <= d <= 51 for d in self.delays):
            raise ValueError(f"--delays: expected integers in [0, 51], got {list(self.delays)}")
        if self.checkpoint and self.server:
            raise ValueError("--checkpoint/--server: the model is in process (a checkpoint) or behind a gateway, "
                             "not both")


class InProcessPolicy:
    """geact_server.Policy.act behind the control loop's policy interface (it never touches the sim,
    so the loop may call it from its policy thread); each call's noise seeded from the episode."""

    name, remote = "served", True

    def __init__(self, model: Any, seed: int):
        self.model, self.seed, self.calls = model, seed, 0

    def act(self, obs: Observation) -> ActionChunk:
        self.calls += 1
        return self.model.act(obs, seed=self.seed * 1000 + self.calls)


class Timed:
    """Keeps each chunk's IDM stage time (its timing_ms["idm"]: compute, in process or on the worker)."""

    def __init__(self, policy: Any):
        self.policy, self.idm_ms = policy, []
        self.name, self.remote = policy.name, policy.remote

    def act(self, obs: Observation) -> ActionChunk:
        chunk = self.policy.act(obs)
        if "idm" in chunk.timing_ms:
            self.idm_ms.append(float(chunk.timing_ms["idm"]))
        return chunk


def run_episode(make_policy: Callable[[SimEnv, Any, int], Any], task: str, seed: int, loop: LoopConfig,
                render: bool, max_steps: int | None) -> dict:
    """One episode; the targets the loop commanded are read before the sim's rate limit."""
    episode = get_task(task).episode(seed)
    env = SimEnv(episode.scene, render=render)
    commanded: list[np.ndarray] = []
    step = env.step

    def recorded(action):
        commanded.append(np.array(action, dtype=np.float64))
        step(action)

    env.step = recorded
    policy = Timed(make_policy(env, episode, seed))
    sim = SimLoop(env, policy, lambda _i: episode.goal, loop)
    try:
        res = sim.run(episode, max_steps=max_steps)
    finally:
        sim.close()
        env.close()
    a = np.array(commanded) if commanded else np.zeros((0, 14))
    joints = arm_joints()
    starts = [c["start"] for c in res.extra.get("chunks", [])[1:]]
    jumps = switch_steps(a, starts, joints)
    return {"task": task, "seed": seed, "success": bool(res.success), "steps": res.steps, "calls": res.calls,
            "error": res.error, "switch_jumps": jumps, "jerk": mean_jerk(a, CONTROL_DT, joints),
            "idm_ms": policy.idm_ms, "latency_ms": list(res.latencies_ms)}


def _cell(policy: str, execution: str, delay: int, episodes: list[dict]) -> dict:
    jumps = [j for e in episodes for j in e["switch_jumps"]]
    idm = [x for e in episodes for x in e["idm_ms"]]
    return {"policy": policy, "execution": execution, "delay": delay, "episodes": len(episodes),
            "success": float(np.mean([e["success"] for e in episodes])),
            "max_switch_step": max(jumps, default=0.0), "mean_switch_step": float(np.mean(jumps)) if jumps else 0.0,
            "mean_jerk": float(np.mean([e["jerk"] for e in episodes])),
            "idm_ms": float(np.median(idm)) if idm else None, "calls": sum(e["calls"] for e in episodes),
            "errors": [e["error"] for e in episodes if e["error"]], "per_episode": episodes}


def _model_factory(s: MatrixSettings) -> tuple[str, Callable, Callable[[], None]]:
    if s.server:
        from geact_proto.client import HttpPolicyClient

        client = HttpPolicyClient(s.server, timeout=30.0, robot_id="chunking")
        return f"served {s.server}", lambda env, ep, seed: RemotePolicy(client), client.close
    import torch

    from geact_server.policy import Policy

    torch.set_num_threads(s.torch_threads)
    model = (Policy.from_checkpoint(s.checkpoint) if s.checkpoint
             else Policy.from_preset(s.preset, seed=0, live_heads=True))
    name = f"{model.model_name} ({s.checkpoint or 'random weights'}, in process)"
    return name, lambda env, ep, seed: InProcessPolicy(model, seed), lambda: None


def run_matrix(s: MatrixSettings, progress: Callable[[str], None] | None = None) -> dict:
    """-> the results.json document: one cell per (policy, execution, delay)."""
    cases = select(suite_cases("pick"), s.tasks)
    seeds = eval_seeds(s.seed, s.episodes)
    name, make_model, close = _model_factory(s)
    policies: list[tuple[str, Callable, bool]] = [("model", make_model, True)]
    if s.expert:
        policies.append(("expert", lambda env, ep, seed: ExpertPolicy(env, lambda _i: ep.goal, seed=seed), False))
    t0 = time.monotonic()
    cells = []
    try:
        for label, make, render in policies:
            # rtc once per Jacobian for the model; the expert ignores the execution state, so once
            modes = [(e, j) for e in s.executions
                     for j in (s.rtc_jacobians if e == "rtc" and label == "model" else s.rtc_jacobians[:1])]
            for execution, jacobian in modes:
                name = f"rtc-{jacobian}" if execution == "rtc" and label == "model" else execution
                for delay in s.delays:
                    loop = LoopConfig(execution=execution, delay_steps=delay, max_guidance=s.max_guidance,
                                      rtc_jacobian=jacobian)
                    eps = [run_episode(make, c.target, seed, loop, render, s.max_steps)
                           for c in cases for seed in seeds]
                    cells.append(_cell(label, name, delay, eps))
                    if progress:
                        progress(f"{label} {execution} D={delay}: SR {cells[-1]['success']:.0%}, "
                                 f"max switch step {cells[-1]['max_switch_step']:.3f} rad")
    finally:
        close()
    return {"schema": "geact-chunking/1", "model": name, "settings": asdict(s), "tasks": [c.target for c in cases],
            "seeds": seeds, "wall_s": time.monotonic() - t0, "cells": cells, "idm_ratios": idm_ratios(cells)}


def idm_ratios(cells: Sequence[dict]) -> dict[str, float]:
    """Per rtc Jacobian: the model's median IDM time with that guidance over the plain one."""
    plain = [x for c in cells if c["policy"] == "model" and not c["execution"].startswith("rtc")
             for e in c["per_episode"] for x in e["idm_ms"]]
    out = {}
    for jac in JACOBIANS:
        guided = [x for c in cells if c["policy"] == "model" and c["execution"] == f"rtc-{jac}"
                  for e in c["per_episode"] for x in e["idm_ms"]]
        if guided and plain:
            out[jac] = float(np.median(guided) / np.median(plain))
    return out

