"""A training source: one LeRobot folder and the embodiment its robot is, checked against the
embodiment's view order and dof before any training starts (errors name the file and field)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

from geact_proto import EMBODIMENTS, get_embodiment
from geact_proto.dataset import DatasetError, LeRobotReader
from geact_proto.dataset.episode import ACTION_KEY, IMAGE_PREFIX, STATE_KEY


@dataclass
class Source:
    ds: LeRobotReader
    embodiment: str

    @property
    def root(self) -> Path:
        return self.ds.root

    @property
    def views(self) -> tuple[str, ...]:
        """The embodiment's view order = the model's view slots (not the folder's order)."""
        return get_embodiment(self.embodiment).views


def _check(ds: LeRobotReader, embodiment: str) -> None:
    spec = get_embodiment(embodiment)
    info = str(ds.root / "meta" / "info.json")
    missing = [v for v in spec.views if v not in ds.views]
    if missing:
        raise DatasetError(info, f"features.{IMAGE_PREFIX}{missing[0]}",
                           f"embodiment {embodiment!r} needs views {list(spec.views)}, dataset has {list(ds.views)}")
    for key in (STATE_KEY, ACTION_KEY):
        feat = ds.info["features"].get(key)
        if feat is not None and list(feat.get("shape", [])) != [spec.dof]:
            raise DatasetError(info, f"features.{key}.shape",
                               f"expected [{spec.dof}] (embodiment {embodiment!r}), got {feat.get('shape')}")


def open_source(root: str | Path, embodiment: Optional[str] = None) -> Source:
    """Open and validate a dataset. The embodiment is `embodiment` or else info.json's robot_type."""
    ds = LeRobotReader(root)  # raises DatasetError naming the file and field
    emb = embodiment or ds.info.get("robot_type")
    if emb not in EMBODIMENTS:
        raise DatasetError(str(ds.root / "meta" / "info.json"), "robot_type",
                           f"{emb!r} is not a served embodiment {list(EMBODIMENTS)}; pass --embodiment")
    _check(ds, emb)
    return Source(ds, emb)


def open_sources(roots: Sequence[str | Path], embodiment: Optional[str] = None) -> list[Source]:
    if not roots:
        raise ValueError("open_sources: expected at least one dataset folder")
    return [open_source(r, embodiment) for r in roots]
