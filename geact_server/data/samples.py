"""Sample construction of appendix B.2: clip end and the eq. 6 frame/action indices.

A sample at f0 inside instruction segment [start, end) has its clip end f0 + T at the segment's
last frame (end - 1), moved by a small jitter and, with probability `p_extend`, pushed to the
last frame of the following segment. T is then clamped to [H + N_s, len - 1 - f0]: the lower
bound keeps the N_s sparse frames distinct and after the dense block (eq. 6 needs T > H), the
upper keeps every frame inside the episode. Episodes without segments (IDM data) use
`default_clip` frames. Dense actions are f0 .. f0+H-1, sparse actions sit at the sparse frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from geact_proto.dataset import Segment

from geact_server.schedule import ScheduleConfig, frame_schedule
from geact_server.validation import require

PHASES = ("coae", "svp", "idm", "cotrain")
# what each phase's samples need from an episode
PHASE_NEEDS = {"coae": (), "svp": ("instructions",), "idm": ("actions",), "cotrain": ("instructions", "actions")}


class NoUsableSamples(ValueError):
    """A phase found no episode it can train on (e.g. SVP on a dataset without instructions)."""


@dataclass(frozen=True)
class SampleConfig:
    jitter: int = 3  # +- frames on the clip end (App. B.2: "a small jitter")
    p_extend: float = 0.1  # "an occasional extension to the end of the following segment"
    default_clip: int = 90  # T for episodes without instruction segments (3 s at 30 Hz)
    stride: int = 1  # f0 candidates every `stride` frames

    def __post_init__(self) -> None:
        o = "SampleConfig"
        require(self.jitter >= 0, o, "jitter", ">= 0", self.jitter)
        require(0.0 <= self.p_extend <= 1.0, o, "p_extend", "in [0, 1]", self.p_extend)
        require(self.default_clip >= 1, o, "default_clip", ">= 1", self.default_clip)
        require(self.stride >= 1, o, "stride", ">= 1", self.stride)

    def to_dict(self) -> dict:
        return asdict(self)


def min_clip(schedule: ScheduleConfig) -> int:
    return schedule.horizon + max(schedule.n_sparse, 1)


def clip_end(f0: int, length: int, segments: Sequence[Segment], seg: int | None, rng: np.random.Generator,
             cfg: SampleConfig, schedule: ScheduleConfig) -> int:
    """T (clip length) for a sample at f0 of an episode of `length` frames; `seg` indexes the
    instruction segment containing f0 (None: no instruction)."""
    jit = int(rng.integers(-cfg.jitter, cfg.jitter + 1)) if cfg.jitter else 0
    extend = rng.random() < cfg.p_extend  # drawn always, so the stream does not depend on the branch
    if seg is None:
        t = cfg.default_clip + jit
    else:
        last = segments[seg].end - 1
        if extend and seg + 1 < len(segments):
            last = segments[seg + 1].end - 1
        t = last - f0 + jit
    return int(min(max(t, min_clip(schedule)), length - 1 - f0))


def sample_indices(f0: int, clip_len: int, schedule: ScheduleConfig) -> dict:
    """Frames [f0, dense..., sparse...] (eq. 6) and action rows (dense f0..f0+H-1, sparse frames)."""
    dense, sparse = frame_schedule(f0, clip_len, schedule)
    return {"frames": [f0, *dense, *sparse], "dense_actions": list(range(f0, f0 + schedule.horizon)),
            "sparse_actions": list(sparse)}


def segment_of(segments: Sequence[Segment], f: int) -> int | None:
    for i, s in enumerate(segments):
        if s.start <= f < s.end:
            return i
    return None


def episode_items(length: int, segments: Sequence[Segment], phase: str, cfg: SampleConfig,
                  schedule: ScheduleConfig) -> list[tuple[int, int]]:
    """(f0, segment index or -1) candidates of one episode for a phase."""
    last_f0 = length - 1 - min_clip(schedule) if phase != "coae" else length - 1
    out = []
    for f0 in range(0, last_f0 + 1, cfg.stride):
        seg = segment_of(segments, f0)
        if "instructions" in PHASE_NEEDS[phase] and seg is None:
            continue
        out.append((f0, -1 if seg is None else seg))
    return out


def build_index(sources, phase: str, cfg: SampleConfig, schedule: ScheduleConfig,
                weights: Mapping[tuple[int, int], int] | None = None) -> np.ndarray:
    """int64 [M, 4] rows (source, episode, f0, segment or -1); raises NoUsableSamples naming why.
    `weights[(source, episode)] = k` repeats that episode's rows k times (0 drops it; unnamed: 1), so
    an epoch draws it k times as often and the sampler stays a plain permutation (resumable)."""
    require(phase in PHASES, "build_index", "phase", f"one of {PHASES}", phase)
    weights = weights or {}
    needs = PHASE_NEEDS[phase]
    rows, why = [], []
    for si, src in enumerate(sources):
        ds = src.ds
        if "actions" in needs and not ds.has_action:
            why.append(f"{ds.root}: no '{'action'}' feature (phase {phase} needs recorded actions)")
            continue
        n_lang = n_short = 0
        for e in range(len(ds)):
            segs = sorted(ds.segments(e), key=lambda s: s.start)
            n_lang += bool(segs)
            items = episode_items(ds.length(e), segs, phase, cfg, schedule)
            n_short += phase != "coae" and ds.length(e) < min_clip(schedule) + 1
            rows.extend((si, e, f0, seg) for f0, seg in items for _ in range(weights.get((si, e), 1)))
        if "instructions" in needs and n_lang == 0:
            why.append(f"{ds.root}: 0 of {len(ds)} episodes have instruction segments (phase {phase} needs them)")
        if n_short:  # only said when it is (part of) the reason
            why.append(f"{ds.root}: {n_short} of {len(ds)} episodes are shorter than {min_clip(schedule) + 1} frames "
                       f"and cannot hold a clip")
    if not rows:
        raise NoUsableSamples(f"phase {phase!r}: no usable samples. " + "; ".join(why))
    return np.asarray(rows, dtype=np.int64)
