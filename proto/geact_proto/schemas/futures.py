"""The decoded predicted frames of one chunk (the SVP's imagined futures, decoded by the CoAE).

They never ride in the chunk: the gateway returns the chunk as soon as the IDM has answered and
decodes the frames beside it, then publishes this message on the robot's futures key
(`geact/v1/robots/{robot_id}/futures`, uint8 arrays in the tensor codec) and keeps it for
`GET /futures/{chunk_id}` (PNG bytes in msgpack, base64 PNG in JSON). docs/serving.md, "Predicted
frames".
"""

from __future__ import annotations

from typing import Any, Optional

from pydantic import field_validator

from geact_proto.errors import ValidationFailure
from geact_proto.keys import check_robot_id
from geact_proto.schemas._arrays import describe
from geact_proto.schemas._base import WireModel, raise_if_error
from geact_proto.schemas._fields import Frame, check_frames, check_timings


class PredictedFrames(WireModel):
    chunk_id: str  # the ActionChunk these frames were imagined for
    frames: dict[str, list[Frame]]  # view -> the 6 predicted frames, in time order
    timing_ms: dict[str, float]  # "decode" (the worker's compute) and "total" (since the request arrived)
    robot_id: Optional[str] = None

    @field_validator("chunk_id", mode="before")
    @classmethod
    def _chunk_id(cls, v: Any) -> str:
        if not isinstance(v, str) or not 1 <= len(v) <= 64:
            raise ValidationFailure("chunk_id", "a chunk id of 1 to 64 characters", describe(v))
        return v

    @field_validator("frames", mode="before")
    @classmethod
    def _frames(cls, v: Any) -> dict[str, list[Frame]]:
        return check_frames(v, "frames")

    @field_validator("timing_ms", mode="before")
    @classmethod
    def _timing(cls, v: Any) -> dict[str, float]:
        return check_timings(v, require_total=True)

    @field_validator("robot_id", mode="before")
    @classmethod
    def _robot_id(cls, v: Any) -> Optional[str]:
        return None if v is None else check_robot_id(v)

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-ready only when every frame is already an encoded string (the gateway's job)."""
        out = self.to_wire()
        if not all(isinstance(f, str) for fs in self.frames.values() for f in fs):
            raise ValidationFailure("frames", "base64 PNG strings for JSON", "raw arrays")
        return out

    @classmethod
    def from_json_dict(cls, d: Any) -> "PredictedFrames":
        raise_if_error(d)
        return cls.from_wire(d)
