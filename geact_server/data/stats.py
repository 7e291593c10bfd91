"""Per-source (embodiment) standardization statistics (App. B.2: "standardized per source"),
returned as NormStats so they land in norm.safetensors of the checkpoint."""

from __future__ import annotations

from collections import defaultdict
from typing import Sequence

import numpy as np
import torch

from geact_proto import MAX_ACTION_DIM, get_embodiment

from geact_server.normalization import NormStats

# Floors for the per-dof standard deviation. A joint that barely moves in the data would otherwise
# turn sensor noise into huge normalized inputs (state) or let a unit of model error move it by a
# full std (actions). A joint that never moves at all (e.g. the idle arm of one-arm data) gets a
# near-zero action std, so the de-normalized command is its recorded value whatever the model says:
# with std 1 the model drifted such joints by ~0.1 rad. Units: rad, or the gripper's normalized units.
CONSTANT = 1e-6  # below this a dof is constant in the data
STATE_STD_FLOOR = 1e-2  # ~0.6 degrees
ACTION_STD_FLOOR = 1e-2
CONSTANT_ACTION_STD = 1e-4  # held exactly: a model error of 1 std moves it by 0.1 mrad


def _mean_std(chunks: list[np.ndarray], dof: int, floor: float, constant_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    mean, std = torch.zeros(MAX_ACTION_DIM), torch.ones(MAX_ACTION_DIM)
    if chunks:
        a = np.concatenate(chunks).astype(np.float64)
        m, s = a.mean(0), a.std(0)
        s = np.where(s < CONSTANT, constant_std, np.maximum(s, floor))
        mean[:dof], std[:dof] = torch.from_numpy(m).float(), torch.from_numpy(s).float()
    return mean, std


def compute_norm_stats(sources: Sequence) -> dict[str, NormStats]:
    """embodiment -> NormStats over every frame of every source of that embodiment."""
    states, actions = defaultdict(list), defaultdict(list)
    for src in sources:
        for e in range(len(src.ds)):
            if src.ds.has_state:
                states[src.embodiment].append(src.ds.state(e))
            if src.ds.has_action:
                actions[src.embodiment].append(src.ds.action(e))
    out = {}
    for emb in {s.embodiment for s in sources}:
        dof = get_embodiment(emb).dof
        sm, ss = _mean_std(states[emb], dof, STATE_STD_FLOOR, STATE_STD_FLOOR)
        am, as_ = _mean_std(actions[emb], dof, ACTION_STD_FLOOR, CONSTANT_ACTION_STD)
        out[emb] = NormStats(sm, ss, am, as_)
    return out
