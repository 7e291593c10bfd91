"""One training run's config, TrainConfig, whose fields are `geact train`'s command line (tyro,
geact_server/tyro_cli.py: a field's type, default and docstring are its flag, so a new field is a
new flag), and the paper's per-phase defaults it fills in."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from tyro.conf import DisallowNone, Positional, UseAppendAction, arg

from geact_server.data.samples import PHASES
from geact_server.models.coae_transfer import TRANSFER_INITS
from geact_server.objectives.kaso import VARIANTS
from geact_server.training.optim import cooldown_steps
from geact_server.tyro_cli import bounded, one_of, text_form

# Paper recipes (App. B.3-B.5); CoAE's are not given in the paper (ours).
PHASE_DEFAULTS = {"coae": dict(batch=8, lr=1e-4, warmup=1000), "svp": dict(batch=8, lr=1e-4, warmup=20_000),
                  "idm": dict(batch=16, lr=1e-4, warmup=5_000), "cotrain": dict(batch=16, lr=1e-4, warmup=5_000)}
NEEDS_VLM = ("svp", "cotrain")
# App. B.3: the SVP's rate is "decayed linearly to zero at the end of pretraining"; the paper gives no
# length, ours is the last 10% of the run (--cooldown; docs/training.md, "Paper fidelity").
PHASE_COOLDOWN = {"svp": 0.1}


def _teacher(item: str) -> dict[str, str]:
    """`--teacher NAME=DIR` (repeatable; tyro merges the items) -> {NAME: DIR}."""
    name, eq, path = item.partition("=")
    if not eq:
        raise ValueError(f"expected NAME=DIR, got {item!r}")
    return {name: path}


def _teacher_flags(teachers: dict[str, str]) -> list[str]:
    """_teacher's inverse, one item per teacher: {NAME: DIR} -> ['NAME=DIR', ...]."""
    return [f"{name}={path}" for name, path in teachers.items()]


DIR = arg(metavar="DIR")
PAPERS = "(default: the paper's)"


@dataclass
class TrainConfig:
    """One training run. Each field is a `geact train` flag (geact_server/tyro_cli.py): its type,
    default and docstring are the flag's; a new field is a new flag."""

    phase: Annotated[str, Positional, one_of(PHASES)]
    """phase to train"""
    data: Annotated[list[str], UseAppendAction, DIR]
    """LeRobot v3 dataset folder (required; once per source)"""
    out: Annotated[str, DIR]
    """output folder (log.jsonl, checkpoints/, latest.json)"""
    preset: str = "small"
    """policy preset: paper, small, sim, debug"""
    init: Annotated[str | None, DIR] = None
    """start from this checkpoint (or a previous --out)"""
    steps: Annotated[int, bounded(int, lo=1)] = 1000
    """optimizer steps of the run"""
    # None: the default the help names, filled in by __post_init__
    batch: Annotated[int | None, bounded(int, lo=1, optional=True), arg(help_behavior_hint=PAPERS)] = None
    """per-process batch"""
    lr: Annotated[float | None, bounded(float, optional=True),
                  arg(help_behavior_hint="(default: the paper's, 1e-4)")] = None
    """peak learning rate"""
    warmup: Annotated[int | None, bounded(int, lo=0, optional=True),
                      arg(help_behavior_hint="(default: the paper's, capped at steps // 10; the log says so)")] = None
    """linear warmup steps"""
    cooldown: Annotated[float | None, bounded(float, lo=0, optional=True),
                        arg(help_behavior_hint="(default: svp 0.1, App. B.3; other phases 0)")] = None
    """final linear decay of the rate to 0 over the last N steps, or this fraction of --steps if < 1"""
    bf16: bool = False
    """bf16 autocast"""
    seed: int = 0
    """seed of the preset's weights, the sample order and the per-sample noise"""
    variant: Annotated[str, one_of(VARIANTS)] = "kaso"
    """cotrain only"""
    log_every: Annotated[int, bounded(int, lo=1)] = 10
    """a log.jsonl line every N steps"""
    ckpt_every: Annotated[int, bounded(int, lo=1)] = 500
    """checkpoint every N steps (and at the end)"""
    ckpt_minutes: Annotated[float, bounded(float, lo=0)] = 5.0
    """also checkpoint every M minutes of wall time (0: steps only)"""
    resume: bool = False
    """continue <out>/latest exactly"""
    # --zero1 / --no-zero1, and neither: the default (DisallowNone: no `--zero1 None`)
    zero1: Annotated[bool | None, DisallowNone,
                     arg(help_behavior_hint="(default: on for the paper preset under torchrun)")] = None
    """ZeRO-1 sharded optimizer state"""
    embodiment: str | None = None
    """overrides info.json robot_type"""
    latent_cache: Annotated[str | None, DIR] = None
    """folder of CoAE-encoded latents (phases after coae)"""
    samples: Annotated[list[str], UseAppendAction, DIR, arg(help=(
        "idm: also train on these folders of pre-encoded samples (recipes.oracle --dagger; "
        "geact_server/data/latent_samples.py)"))] = field(default_factory=list)
    samples_share: Annotated[float, bounded(float, lo=0.01, hi=0.99), arg(help=(
        "idm with --samples: about this fraction of the draws comes from them (they are repeated or not; a few "
        "hundred DAgger states would else drown in demonstrations)"))] = 0.5
    episode_weights: Annotated[str | None, arg(metavar="FILE")] = None
    """JSON of per-episode draw weights (geact_server/data/weights.py; recipes.reach_weights writes one)"""
    lpips: Annotated[str | None, DIR] = None
    """coae: local LPIPS weights folder"""
    teachers: Annotated[dict[str, str], text_form(_teacher, _teacher_flags, metavar="NAME=DIR", repeatable=True),
                        arg(name="teacher", help="coae: frozen alignment teacher (a local model folder, or "
                            "NAME=vlm: the preset VLM's own vision tower)")] = field(default_factory=dict)
    p_goal: Annotated[float, bounded(float, lo=0, hi=1)] = 0.05
    """svp: fraction of goal-frame samples (null-text tokens; App. B.3)"""
    adv_weight: Annotated[float, bounded(float, lo=0)] = 0.1
    """coae: adversarial (PatchGAN) weight; 0 = off"""
    colour_weight: Annotated[float, bounded(float, lo=0)] = 0.0
    """coae: saturation-weighted reconstruction term (phases.colour_saliency)"""
    workers: Annotated[int, bounded(int, lo=0)] = 0
    """data-loader processes preparing the next batches while a step runs (0: the training process itself)"""
    keep_decoded: Annotated[int, bounded(int, lo=0)] = 0
    """episodes kept decoded in memory (by each data-loader process with --workers)"""
    keep_checkpoints: Annotated[int, bounded(int, lo=1)] = 3
    """newest checkpoints kept in <out>/checkpoints (older ones are deleted)"""
    latent_stats_samples: Annotated[int, bounded(int, lo=1)] = 256
    """coae: rows encoded for the per-channel latent statistics"""
    progress: bool = True
    """progress bar on stderr"""
    init_dcae: Annotated[str | None, DIR] = None
    """coae: start from this local diffusers DC-AE folder, widening its latent (Sec. 3.1)"""
    dcae_transfer: Annotated[str, one_of(TRANSFER_INITS)] = "random"
    """with --init-dcae: random (paper: new latent channels random) or copy (function-preserving)"""
    notes: list = field(default_factory=list, init=False)  # caps and choices, written to the start event

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise ValueError(f"TrainConfig.phase: expected one of {PHASES}, got {self.phase!r}")
        if not self.data:  # tyro takes a repeatable flag left out as none at all
            raise ValueError("TrainConfig.data: expected at least one dataset folder (--data DIR), got none")
        d = PHASE_DEFAULTS[self.phase]
        self.batch = self.batch or d["batch"]
        self.lr = self.lr if self.lr is not None else d["lr"]
        if self.steps < 1 or self.batch < 1:
            raise ValueError(f"TrainConfig: steps and batch must be >= 1, got {self.steps}, {self.batch}")
        if self.warmup is None:
            self.warmup = min(d["warmup"], max(1, self.steps // 10))
            if self.warmup < d["warmup"]:
                self.notes.append(f"warmup: the {self.phase} default of {d['warmup']} steps capped at {self.warmup} "
                                  f"(steps // 10) for this {self.steps}-step run; --warmup sets it")
        elif self.warmup >= self.steps:
            self.notes.append(f"warmup: {self.warmup} steps >= steps={self.steps}: the rate never reaches lr={self.lr}")
        want = self.cooldown if self.cooldown is not None else PHASE_COOLDOWN.get(self.phase, 0)
        if want < 0:
            raise ValueError(f"TrainConfig.cooldown: expected >= 0 (steps, or a fraction < 1), got {want}")
        cooldown = cooldown_steps(want, self.steps)
        room = max(0, self.steps - self.warmup)
        if cooldown > room:
            self.notes.append(f"cooldown: {cooldown} steps capped at {room} (steps - warmup)")
            cooldown = room
        self.cooldown = cooldown
        if self.init_dcae is not None:
            if self.phase != "coae":
                raise ValueError(f"TrainConfig.init_dcae: only for phase coae, got phase {self.phase!r}")
            if self.init is not None:
                raise ValueError("TrainConfig: give --init (a checkpoint) or --init-dcae (a DC-AE folder), not both")
        if self.dcae_transfer not in TRANSFER_INITS:
            raise ValueError(f"TrainConfig.dcae_transfer: expected one of {TRANSFER_INITS}, got {self.dcae_transfer!r}")
