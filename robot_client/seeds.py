"""Which episode seeds are for recording demonstrations and which are for evaluation.

A task's episode is a pure function of its seed (layout, colours, OOD draws), so an evaluation
seed that was also a recording seed scores the policy on a scene it was trained on. The seed
space is therefore split once, here:

- `robot_client record` demonstrations use seeds >= RECORD_SEED_BASE (its --seed defaults to it);
- `robot_client eval` episode seeds must be < RECORD_SEED_BASE, and eval refuses any range that
  reaches into the recording half.

A LeRobot dataset written by `record` does not store its seeds (geact_proto.dataset's episode
metadata has no seed column), so eval cannot check a dataset's seeds; this split is the guarantee.
"""

from __future__ import annotations

RECORD_SEED_BASE = 1_000_000


def eval_seeds(seed: int, episodes: int) -> list[int]:
    """The evaluation seeds seed, seed+1, ..., seed+episodes-1; ValueError (naming --seed, the
    allowed range and the received range) when any of them is negative or a recording seed."""
    if episodes < 1:
        raise ValueError(f"--episodes: expected >= 1, got {episodes}")
    last = seed + episodes - 1
    if seed < 0 or last >= RECORD_SEED_BASE:
        raise ValueError(
            f"--seed: expected evaluation seeds in [0, {RECORD_SEED_BASE}) (seeds >= RECORD_SEED_BASE = "
            f"{RECORD_SEED_BASE} are reserved for `robot_client record` demonstrations), got --seed {seed} "
            f"with --episodes {episodes}, i.e. seeds {seed}..{last}")
    return list(range(seed, seed + episodes))


def training_seeds(seed: int, episodes: int) -> list[int]:
    """Seeds for collecting training data by other means than `record` (DAgger rollouts,
    recipes/oracle.py --dagger): the recording half only, so no evaluation scene is trained on."""
    if episodes < 1:
        raise ValueError(f"--episodes: expected >= 1, got {episodes}")
    if seed < RECORD_SEED_BASE:
        raise ValueError(f"--seed: expected a training seed >= RECORD_SEED_BASE = {RECORD_SEED_BASE} (seeds below "
                         f"it are held out for evaluation), got --seed {seed}")
    return list(range(seed, seed + episodes))
