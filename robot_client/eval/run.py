"""Runs a suite over the remote policy path (or the in-process re-planning expert) and returns the
results.json document.

Every episode goes through the functions `simulate --policy remote` and `stress --policy remote`
use (control.run.run_episode, stress.harness.run_trial) with one shared client, so an eval number
and a simulate number for the same task and seed are the same measurement; `--policy expert` runs
`simulate --policy expert`'s episodes, headless (the expert reads the sim, not pixels).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Annotated, Protocol

from tyro.conf import UseAppendAction, arg

from robot_client.control.expert_policy import MODEL as EXPERT_MODEL
from robot_client.control.loop import LoopConfig
from robot_client.control.metrics import EpisodeResult
from robot_client.control.run import RunConfig, policy_client, run_episode
from robot_client.eval import report
from robot_client.eval.suites import FAMILY_SUITES, SUITES, Case, select, suite_cases
from robot_client.seeds import RECORD_SEED_BASE, eval_seeds
from robot_client.stress.harness import run_trial

log = logging.getLogger("robot_client")

POLICIES = ("remote", "expert")
# The stress harness drives only the scripted and remote policies; `ood` holds pick tasks only.
EXPERT_SUITES = (*FAMILY_SUITES, "ood")


class Progress(Protocol):
    def start(self, case: Case, total: int) -> None: ...

    def episode(self, case: Case, result: EpisodeResult) -> None: ...


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation; `robot_client eval`'s command line is these fields (tyro: type, default, help)."""

    suite: Annotated[str, arg(help=" | ".join(SUITES))]
    server: str | None = None  # gateway URL (HTTP POST /act) ...
    """gateway URL (HTTP POST /act); or --zenoh"""
    zenoh: str | None = None  # ... or its Zenoh endpoint: exactly one of the two
    """Zenoh endpoint of the gateway; or --server"""
    secure: Annotated[str | None, arg(metavar="DIR")] = None
    """with --zenoh: the security profile (`geact certs DIR`): TLS and this robot's own credentials"""
    episodes: int = 10
    """episodes per task (seeds S .. S+N-1)"""
    seed: Annotated[int, arg(help=f"first episode seed S; S+N-1 must be < {RECORD_SEED_BASE}")] = 0
    tasks: Annotated[tuple[str, ...], UseAppendAction, arg(name="task")] = ()  # empty: all
    """only this task / scenario of the suite"""
    loop: LoopConfig = LoopConfig()
    """the control loop"""
    timeout_s: Annotated[float, arg(name="timeout")] = 10.0
    """seconds per policy call"""
    token: Annotated[str | None, arg(help_behavior_hint="(default: $GEACT_API_TOKEN)")] = None
    """the gateway's bearer token"""
    policy: Annotated[str, arg(help="remote (a gateway: --server or --zenoh) | expert (the in-process re-planning "
                                    "expert: no gateway; task suites only)")] = "remote"

    def __post_init__(self) -> None:
        if self.suite not in SUITES:
            raise ValueError(f"--suite: expected one of {list(SUITES)}, got {self.suite!r}")
        if self.policy not in POLICIES:
            raise ValueError(f"--policy: expected {'|'.join(POLICIES)}, got {self.policy!r}")
        if self.secure is not None and not self.zenoh:
            raise ValueError(f"--secure {self.secure}: the secured bus is the Zenoh path; give --zenoh ENDPOINT too")
        if self.policy == "expert":
            self._check_expert()
        elif bool(self.server) == bool(self.zenoh):
            got = "both" if self.server else "neither"
            raise ValueError(f"--server/--zenoh: expected exactly one (a gateway URL or a Zenoh endpoint), got {got}")
        eval_seeds(self.seed, self.episodes)  # refuses recording seeds before anything runs

    def _check_expert(self) -> None:
        if self.server or self.zenoh:
            got = " and ".join(f"{k} {v}" for k, v in (("--server", self.server), ("--zenoh", self.zenoh)) if v)
            raise ValueError(f"--server/--zenoh: --policy expert runs in-process, expected neither, got {got}")
        if self.suite not in EXPERT_SUITES:
            raise ValueError(f"--suite: --policy expert runs the task suites {list(EXPERT_SUITES)}, got {self.suite!r}")

    @property
    def seeds(self) -> list[int]:
        return eval_seeds(self.seed, self.episodes)

    def cases(self) -> list[Case]:
        return select(suite_cases(self.suite), self.tasks)


def _episode(cfg: EvalConfig, case: Case, seed: int, client) -> EpisodeResult:
    try:
        if case.kind == "stress":
            return run_trial(case.target, seed, policy="remote", client=client, loop_cfg=cfg.loop, ood=case.ood_spec())
        rc = RunConfig(task=case.target, policy=cfg.policy, server=cfg.server or "", zenoh=cfg.zenoh, seed=seed,
                       loop=cfg.loop, ood=case.ood_spec(), timeout_s=cfg.timeout_s, token=cfg.token,
                       render=cfg.policy == "remote")
        return run_episode(rc, seed, client)
    except Exception as e:  # one broken episode is a recorded error, not a lost evaluation
        log.warning("%s seed %d: %s: %s", case.name, seed, type(e).__name__, e)
        return EpisodeResult(case.target, seed, "", False, False, 0, error=f"{type(e).__name__}: {e}")


def _model(client) -> str | None:
    """The server's model name for the report (HTTP /metadata); None when it cannot say."""
    try:
        return client.metadata().model if hasattr(client, "metadata") else None
    except Exception:
        return None


def run_suite(cfg: EvalConfig, progress: Progress | None = None, client=None) -> dict:
    """Run every case of the suite on cfg.seeds; returns the results.json document (report.py)."""
    cases, seeds = cfg.cases(), cfg.seeds
    own = client is None and cfg.policy == "remote"
    if own:
        client = policy_client(cfg.server, cfg.zenoh, cfg.timeout_s, cfg.token, cfg.loop.robot_id, secure=cfg.secure)
    t0, started = time.monotonic(), time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rows = []
    try:
        model = EXPERT_MODEL if cfg.policy == "expert" else _model(client)
        for case in cases:
            if progress:
                progress.start(case, len(seeds))
            results = []
            for s in seeds:
                results.append(_episode(cfg, case, s, client))
                if progress:
                    progress.episode(case, results[-1])
            rows.append(report.case_record(case, results))
    finally:
        if own:
            client.close()
    return report.document(cfg, rows, model=model, started=started, wall_s=time.monotonic() - t0)
