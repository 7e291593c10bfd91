"""Wire schemas for every hop (docs/design.md section 1); the mechanism lives in `_base.WireModel`, the
field types (each carrying its check) in `_types`."""

from geact_proto.schemas._base import WireModel, WirePart, is_error_reply, new_request_id, raise_if_error
from geact_proto.schemas.action import ActionChunk
from geact_proto.schemas.execution import DEFAULT_MAX_GUIDANCE, JACOBIANS, ExecutionState
from geact_proto.schemas.futures import PredictedFrames
from geact_proto.schemas.hops import (
    DecodeRequest,
    DecodeResult,
    EncodeRequest,
    EncodeResult,
    GroundingRequest,
    GroundingResult,
    IdmRequest,
    IdmResult,
    PlanRequest,
    PlanResult,
    StageRequest,
    StageResult,
)
from geact_proto.schemas.metadata import ChunkInfo, EmbodimentInfo, Metadata
from geact_proto.schemas.observation import Observation
from geact_proto.schemas.wire_error import WireError, error_packb

__all__ = [
    "ActionChunk", "ChunkInfo", "DEFAULT_MAX_GUIDANCE", "JACOBIANS", "DecodeRequest", "DecodeResult", "EmbodimentInfo",
    "EncodeRequest", "EncodeResult", "ExecutionState", "GroundingRequest", "GroundingResult", "IdmRequest",
    "IdmResult", "Metadata", "Observation", "PlanRequest", "PlanResult", "PredictedFrames", "StageRequest",
    "StageResult", "WireError", "WireModel", "WirePart",
    "error_packb", "is_error_reply", "new_request_id", "raise_if_error",
]
