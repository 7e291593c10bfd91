"""`python -m recipes.oracle`: closed-loop gates with oracle inputs, so a failure names its stage.

Three policies drive the same simulated robot through the same execute-30-of-52 chunk loop
(robot_client.control.loop.SimLoop) on the same held-out seeds, and write the same results.json /
results.md / results.png (Wilson intervals) as `robot_client eval`:

  expert         the replanning scripted expert (robot_client.experts.replan): the ceiling of the
                 chunk loop itself, with privileged sim state
  oracle-future  the checkpoint's CoAE + IDM fed **true** futures: the expert replanned from the current
                 state, rolled forward in a cloned simulator, rendered on the eq. 6 frame schedule and
                 CoAE-encoded; the planner is skipped. It gates the IDM: if it fails here, no planner can help
  model          the checkpoint's planner + IDM in process (Policy.act): what `geact serve` serves,
                 without the hops (the served figure stays the one that counts, recipes.evaluate)

`--dagger DIR` (oracle-future or model) also writes, at every state the policy visits, the IDM sample
the expert would have given there: current + true-future latents, proprio and the expert's actions
(geact_server.data.latent_samples). Training the IDM on them (`geact train idm --samples DIR`) is
DAgger (Ross et al. 2011): the IDM learns to act from the states its own errors lead to, which
expert demonstrations never contain.

This module sits in recipes/ because it needs both sides: the simulator (robot_client) and the
in-process model (geact_server); robot_client itself never imports geact_server.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from geact_proto import (
    DENSE_ACTIONS,
    EXECUTE_N,
    SPARSE_ACTION_ROWS,
    ActionChunk,
    IdmResult,
    Observation,
    assemble_chunk,
)

from geact_server.data.cache import coae_hash
from geact_server.data.latent_samples import SampleWriter
from geact_server.policy import Policy
from geact_server.schedule import frame_schedule
from robot_client.control.expert_policy import ExpertPolicy
from robot_client.control.loop import LoopConfig, SimLoop
from robot_client.control.metrics import EpisodeResult
from robot_client.control.policy import PolicyGaveUp
from robot_client.eval import report
from robot_client.eval.progress import EvalProgress
from robot_client.eval.suites import select, suite_cases
from robot_client.experts.replan import replan_pick
from robot_client.experts.trajectory import TrajectoryError
from robot_client.seeds import eval_seeds, training_seeds
from robot_client.sim.env import VIEWS, SimEnv
from robot_client.tasks import OOD, get_task

POLICIES = ("expert", "oracle-future", "model")
# A recorded demonstration ends HOLD_AFTER (54) steps after success; the replanned trajectory ends
# 0.6 s (18 rows) after the lift that succeeds. Extending it by the difference puts the sparse frames
# (eq. 6: they partition (f0 + H, f0 + T]) where the IDM saw them in training: at the clip end.
CLIP_TAIL = 36
MAX_CLIP = 400


def clone_state(src: SimEnv, dst: SimEnv) -> None:
    """dst becomes an exact copy of src's physics (same scene, so the same model layout)."""
    mujoco.mj_copyData(dst.data, dst.model, src.data)
    dst.last_action = src.last_action.copy()
    dst.steps = src.steps


def true_future(env: SimEnv, clone: SimEnv, traj: np.ndarray, schedule) -> tuple[dict, list[int], int]:
    """Roll `traj` (row 0 = the action due now) forward in `clone` from env's state and render the
    eq. 6 frames. -> (view -> uint8 [6, H, W, 3], the frame offsets, the clip length T)."""
    clip = int(min(max(len(traj) + CLIP_TAIL, schedule.horizon + max(schedule.n_sparse, 1)), MAX_CLIP))
    dense, sparse = frame_schedule(0, clip, schedule)
    want = dense + sparse
    clone_state(env, clone)
    out = {v: [] for v in VIEWS}
    for k in range(1, want[-1] + 1):
        clone.step(traj[min(k - 1, len(traj) - 1)])  # frame k is seen after actions 0..k-1
        if k in want:
            for v, img in clone.render().items():
                out[v].append(img)
    return {v: np.stack(f) for v, f in out.items()}, want, clip


def expert_rows(traj: np.ndarray, sparse: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The expert's dense rows 0..51 and its actions at the sparse frames (App. B.2's targets)."""
    idx = np.minimum(np.arange(DENSE_ACTIONS), len(traj) - 1)
    return traj[idx], traj[np.minimum(np.asarray(sparse), len(traj) - 1)]


class _Harness:
    """What the model-driven policies share: the in-process model, a cloned sim for true futures,
    the expert's per-episode state, and the DAgger writer."""

    def __init__(self, env: SimEnv, goal, model: Policy, seed: int, noise_scale: float | None,
                 dagger: SampleWriter | None):
        self.env, self.goal, self.model, self.noise_scale, self.dagger = env, goal, model, noise_scale, dagger
        self.gen = torch.Generator().manual_seed(seed)
        self.expert_state: dict = {}
        self._clone: SimEnv | None = None

    @property
    def clone(self) -> SimEnv:
        if self._clone is None:
            self._clone = SimEnv(self.env.scene, render=True)
        return self._clone

    def oracle(self) -> tuple[np.ndarray, dict, list[int]]:
        try:
            traj = replan_pick(self.env, self.goal, self.expert_state)
        except TrajectoryError as e:  # e.g. the object was knocked out of reach: no true future exists
            raise PolicyGaveUp(f"the expert has no plan from this state: {e}") from e
        frames, want, _ = true_future(self.env, self.clone, traj, self.model.cfg.schedule)
        return traj, frames, want

    def encode(self, images: dict, future: dict | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> current [1, V, 1, N, C] and (when given) future [1, V, 6, N, C] latents, one CoAE call."""
        cur = np.stack([images[v] for v in VIEWS])[None]  # [1, V, H, W, 3]
        if future is None:
            return self.model.encode(torch.from_numpy(cur)), None
        fut = np.stack([future[v] for v in VIEWS], axis=1)  # [6, V, H, W, 3]
        z = self.model.encode(torch.from_numpy(np.concatenate([cur, fut])))  # [7, V, 1, N, C]
        return z[:1], z[1:, :, 0].transpose(0, 1)[None]  # future [1, V, 6, N, C]

    def act_from(self, obs: Observation, current: torch.Tensor, future: torch.Tensor, t0: float,
                 timing: dict) -> ActionChunk:
        state = torch.zeros(1, self.model.cfg.idm.action_dim)
        state[0, : len(obs.state)] = torch.from_numpy(np.asarray(obs.state, np.float32))
        t = time.perf_counter()
        dense, sparse = self.model.inverse_dynamics(current, future, state, [obs.embodiment], generator=self.gen,
                                                    noise_scale=self.noise_scale)
        timing["idm"] = (time.perf_counter() - t) * 1e3
        timing["total"] = (time.perf_counter() - t0) * 1e3
        dof = len(obs.state)
        idm = IdmResult(actions=dense[0, :, :dof].numpy(), sparse_actions=sparse[0, :, :dof].numpy())
        return assemble_chunk(idm, self.model.cfg.schedule.chunk, model=self.model.model_name, timing_ms=timing,
                              robot_id=obs.robot_id)

    def record(self, obs: Observation, current: torch.Tensor, future: torch.Tensor, traj: np.ndarray,
               want: list[int]) -> None:
        """One DAgger sample: what the expert would do from this visited state, with its true future."""
        dense, sparse = expert_rows(traj, want[len(want) - len(SPARSE_ACTION_ROWS):])
        self.dagger.add(current[0], future[0], np.asarray(obs.state, np.float32), dense, sparse,
                        frame_index=[0, *want])

    def close(self) -> None:
        if self._clone is not None:
            self._clone.close()


class OracleFuturePolicy(_Harness):
    """The checkpoint's CoAE + IDM on true futures (the planner skipped)."""

    name, remote = "oracle-future", False

    def act(self, obs: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        traj, frames, want = self.oracle()
        timing = {"oracle": (time.perf_counter() - t0) * 1e3}
        t = time.perf_counter()
        current, future = self.encode(obs.images, frames)
        timing["encode"] = (time.perf_counter() - t) * 1e3
        if self.dagger is not None:
            self.record(obs, current, future, traj, want)
        return self.act_from(obs, current, future, t0, timing)


class ModelPolicy(_Harness):
    """The checkpoint's planner + IDM (Policy.act's stages), in process."""

    name, remote = "model", False

    def act(self, obs: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        current, _ = self.encode(obs.images)
        grounding = self.model.ground(torch.from_numpy(obs.images[VIEWS[0]])[None], [obs.instruction])
        future = self.model.plan(current, grounding, generator=self.gen)
        timing = {"plan": (time.perf_counter() - t0) * 1e3}
        if self.dagger is not None:
            try:
                traj, frames, want = self.oracle()
                self.record(obs, current, self.encode(obs.images, frames)[1], traj, want)
            except PolicyGaveUp:  # no label for this state; the model itself goes on
                pass
        return self.act_from(obs, current, future, t0, timing)


def make_policy(kind: str, env: SimEnv, episode, model: Policy | None, seed: int, noise_scale: float | None,
                dagger: SampleWriter | None):
    if kind == "expert":
        return ExpertPolicy(env, lambda _i: episode.goal, seed=seed)
    cls = OracleFuturePolicy if kind == "oracle-future" else ModelPolicy
    return cls(env, episode.goal, model, seed, noise_scale, dagger)


def run_episode(kind: str, task: str, seed: int, model: Policy | None, ood: OOD = OOD(),
                noise_scale: float | None = None, dagger: SampleWriter | None = None,
                execute_n: int = EXECUTE_N, max_steps: int | None = None) -> EpisodeResult:
    episode = get_task(task).episode(seed, ood)
    env = SimEnv(episode.scene, render=kind != "expert")
    policy = make_policy(kind, env, episode, model, seed, noise_scale, dagger)
    loop = SimLoop(env, policy, lambda _i: episode.goal, LoopConfig(execute_n=execute_n))
    try:
        res = loop.run(episode, max_steps=max_steps)
    finally:
        loop.close()
        if hasattr(policy, "close"):
            policy.close()
        env.close()
    if dagger is not None:
        dagger.end_episode(f"{task}:{seed}")
    return res


@dataclass(frozen=True)
class _Doc:
    """The fields report.document reads from an EvalConfig (policy "expert" marks it in-process)."""

    suite: str
    episodes: int
    seed: int
    server: str | None = None
    zenoh: str | None = None
    policy: str = "expert"


def run_suite(kind: str, checkpoint: str | None, suite: str = "pick", episodes: int = 20, seed: int = 0,
              tasks: tuple[str, ...] = (), ood: str | None = None, noise_scale: float | None = None,
              dagger: str | None = None, progress=None, max_steps: int | None = None,
              execute_n: int = EXECUTE_N) -> dict:
    """`max_steps` cuts every episode short (the tests); None keeps each task's own limit.
    `execute_n` rows of each chunk run before the next call (the paper's 30, App. B.6)."""
    if kind not in POLICIES:
        raise ValueError(f"--policy: expected one of {list(POLICIES)}, got {kind!r}")
    if kind != "expert" and not checkpoint:
        raise ValueError(f"--checkpoint: policy {kind!r} needs a checkpoint, got none")
    if dagger and kind == "expert":
        raise ValueError("--dagger: the expert visits only its own states; use oracle-future or model")
    model = Policy.from_checkpoint(checkpoint, components=("vlm", "coae", "svp", "idm")) if kind != "expert" else None
    writer = SampleWriter(dagger, "aloha", coae_hash(model.coae)) if dagger else None
    if model is not None and noise_scale is None:
        noise_scale = model.cfg.idm_noise
    cases = select(suite_cases(suite), tasks)
    # DAgger labels training data, so it runs on training seeds; gates run on held-out ones.
    seeds = training_seeds(seed, episodes) if dagger else eval_seeds(seed, episodes)
    spec = OOD.parse(ood) if ood else OOD()
    t0, started = time.monotonic(), time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rows = []
    for case in cases:
        if progress:
            progress.start(case, len(seeds))
        results = []
        for s in seeds:
            results.append(run_episode(kind, case.target, s, model, case.ood_spec() if case.ood else spec,
                                       noise_scale, writer, execute_n=execute_n, max_steps=max_steps))
            if progress:
                progress.episode(case, results[-1])
        rows.append(report.case_record(case, results))
    name = "replan-expert" if model is None else f"{model.model_name} ({kind}, IDM noise x{noise_scale:g})"
    doc = report.document(_Doc(suite, episodes, seed), rows, model=name, started=started,
                          wall_s=time.monotonic() - t0)
    doc.update(transport="in-process", policy=kind, noise_scale=noise_scale, checkpoint=checkpoint,
               execute_n=execute_n)
    if writer is not None:
        doc["dagger"] = writer.close()
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m recipes.oracle", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, choices=POLICIES)
    ap.add_argument("--checkpoint", help="checkpoint folder (oracle-future and model)")
    ap.add_argument("--suite", default="pick")
    ap.add_argument("--episodes", type=int, default=20, help="held-out seeds per task")
    ap.add_argument("--seed", type=int, default=0,
                    help="first seed: held out (< 1,000,000) for a gate, a training seed with --dagger")
    ap.add_argument("--task", action="append", default=[], help="only these tasks (repeatable)")
    ap.add_argument("--ood", default=None, help="one OOD switch for every case, as robot_client spells it")
    ap.add_argument("--noise-scale", type=float, default=None,
                    help="IDM sampler noise (default: the checkpoint's idm_noise, as served)")
    ap.add_argument("--execute-n", type=int, default=EXECUTE_N,
                    help=f"rows of each chunk run before the next call (default {EXECUTE_N}, the paper's)")
    ap.add_argument("--dagger", default=None, metavar="DIR", help="also write expert-labelled IDM samples here")
    ap.add_argument("--out", required=True, help="folder for results.json / results.md / results.png")
    a = ap.parse_args(argv)
    with EvalProgress() as progress:
        doc = run_suite(a.policy, a.checkpoint, a.suite, a.episodes, a.seed, tuple(a.task), a.ood, a.noise_scale,
                        a.dagger, progress=progress, execute_n=a.execute_n)
    paths = report.write(doc, a.out)
    print(report.markdown(doc))
    print(json.dumps({"macro": doc["macro"], "files": [str(p) for p in paths]}), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
