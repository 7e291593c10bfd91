"""The reply a robot executes: 52 dense + 2 sparse actions, execute the first 30 at 30 Hz.

It is what the gateway returns from POST /act and publishes on the robot's action key. A robot
must never apply a chunk shaped for another embodiment, hence `validate_for` on the client side.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np
from pydantic import Field, field_validator, model_validator

from geact_proto.constants import DENSE_ACTIONS, DT, EXECUTE_N, PROTOCOL_VERSION, SPARSE_ACTIONS
from geact_proto.embodiments import get_embodiment
from geact_proto.errors import ErrorCode, ValidationFailure
from geact_proto.keys import check_robot_id
from geact_proto.schemas._arrays import describe, require_positive_finite
from geact_proto.schemas._base import WireModel, new_request_id, raise_if_error
from geact_proto.schemas._fields import Frame, check_frames, check_timings, coerce_actions


class ActionChunk(WireModel):
    actions: np.ndarray  # float32 [52, dof]
    sparse_actions: np.ndarray  # float32 [2, dof]
    execute_n: int = EXECUTE_N
    dt: float = DT
    chunk_id: str = Field(default_factory=new_request_id)
    timing_ms: dict[str, float]  # per stage, plus "total"
    model: str
    protocol: str = PROTOCOL_VERSION
    robot_id: Optional[str] = None
    future_frames: Optional[dict[str, list[Frame]]] = None  # view -> predicted frames, if asked

    @field_validator("actions", mode="before")
    @classmethod
    def _actions(cls, v: Any) -> np.ndarray:
        return coerce_actions(v, "actions", rows=None)

    @field_validator("sparse_actions", mode="before")
    @classmethod
    def _sparse(cls, v: Any) -> np.ndarray:
        return coerce_actions(v, "sparse_actions", rows=None)

    @field_validator("execute_n", mode="before")
    @classmethod
    def _execute_n(cls, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= DENSE_ACTIONS:
            raise ValidationFailure("execute_n", f"an integer in [1, {DENSE_ACTIONS}]", describe(v))
        return int(v)

    @field_validator("dt", mode="before")
    @classmethod
    def _dt(cls, v: Any) -> float:
        return require_positive_finite(v, "dt")

    @field_validator("timing_ms", mode="before")
    @classmethod
    def _timing(cls, v: Any) -> dict[str, float]:
        return check_timings(v, require_total=True)

    @field_validator("protocol", mode="before")
    @classmethod
    def _protocol(cls, v: Any) -> str:
        if v != PROTOCOL_VERSION:
            raise ValidationFailure("protocol", repr(PROTOCOL_VERSION), describe(v), code=ErrorCode.PROTOCOL_MISMATCH)
        return v

    @field_validator("robot_id", mode="before")
    @classmethod
    def _robot_id(cls, v: Any) -> Optional[str]:
        return None if v is None else check_robot_id(v)

    @field_validator("future_frames", mode="before")
    @classmethod
    def _frames(cls, v: Any) -> Optional[dict[str, list[Frame]]]:
        return None if v is None else check_frames(v, "future_frames")

    @model_validator(mode="after")
    def _consistent(self) -> "ActionChunk":
        dof = self.actions.shape[1]
        if self.sparse_actions.shape[1] != dof:
            raise ValidationFailure("sparse_actions", f"float array of shape (k, {dof}) (dof of actions)",
                                    describe(self.sparse_actions))
        if self.execute_n > self.actions.shape[0]:
            raise ValidationFailure("execute_n", f"at most the {self.actions.shape[0]} dense actions sent",
                                    self.execute_n)
        return self

    @property
    def dof(self) -> int:
        return int(self.actions.shape[1])

    @property
    def to_execute(self) -> np.ndarray:
        """The dense actions the robot runs before asking again."""
        return self.actions[: self.execute_n]

    def validate_for(self, embodiment: str) -> "ActionChunk":
        """Raise unless this chunk is exactly (52 + 2) x dof of `embodiment`; returns self."""
        emb = get_embodiment(embodiment)
        for field, arr, rows in (("actions", self.actions, DENSE_ACTIONS),
                                 ("sparse_actions", self.sparse_actions, SPARSE_ACTIONS)):
            if arr.shape != (rows, emb.dof):
                raise ValidationFailure(field, f"float32 array of shape ({rows}, {emb.dof}) for {emb.name}",
                                        describe(arr))
        for view in self.future_frames or {}:
            if view not in emb.views:
                raise ValidationFailure(f"future_frames.{view}", f"views of {emb.name}: {list(emb.views)}",
                                        f"an extra view {view!r}")
        return self

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-ready: arrays as lists of floats. Frames are kept only if already strings
        (encoding images is the gateway's business, not the protocol's)."""
        out = self.to_wire()
        out["actions"] = self.actions.tolist()
        out["sparse_actions"] = self.sparse_actions.tolist()
        frames = self.future_frames
        if frames is None or not all(isinstance(f, str) for fs in frames.values() for f in fs):
            out.pop("future_frames")
        return out

    @classmethod
    def from_json_dict(cls, d: Any) -> "ActionChunk":
        raise_if_error(d)
        return cls.from_wire(d)
