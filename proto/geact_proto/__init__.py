"""geact_proto: the GE-Act wire contract (schemas, tensor codec, embodiments, Zenoh keys). No torch.

Depends on numpy, msgpack and pydantic only (ml_dtypes optional, for bfloat16; Pillow optional,
to letterbox camera frames that are not 256x384: images.py), so a robot can install it alone
(docs/design.md section 5.4).
"""

from geact_proto.assemble import ChunkSchedule, assemble_chunk
from geact_proto.codec import ARRAY_EXT_CODE, DEFAULT_MAX_BYTES, DTYPE_NAMES, decode_array, encode_array, packb, unpackb
from geact_proto.constants import (
                               CHUNK_SPAN,
                               CONTROL_HZ,
                               DENSE_ACTIONS,
                               DENSE_KEYFRAME_OFFSETS,
                               DENSE_KEYFRAMES,
                               DT,
                               EXECUTE_N,
                               IMAGE_SIZE,
                               KEYFRAME_STRIDE,
                               MAX_ACTION_DIM,
                               MAX_IMAGE_SIDE,
                               MAX_INSTRUCTION_CHARS,
                               PREDICTED_FRAMES,
                               PROTOCOL_VERSION,
                               SPARSE_ACTION_ROWS,
                               SPARSE_ACTIONS,
)
from geact_proto.embodiments import (
                               EMBODIMENT_REGISTRY,
                               EMBODIMENTS,
                               Embodiment,
                               embodiment_names,
                               get_embodiment,
                               pad_to_model,
                               unpad,
)
from geact_proto.errors import (
                               CodecError,
                               ErrorCode,
                               ErrorEnvelope,
                               InternalError,
                               MethodNotAllowed,
                               NotFound,
                               PayloadTooLarge,
                               ProtocolError,
                               ProtocolMismatch,
                               RequestTimeout,
                               StageTimeout,
                               StageUnavailable,
                               Unauthenticated,
                               UnsupportedMedia,
                               ValidationFailure,
                               error_from_envelope,
)
from geact_proto.images import letterbox
from geact_proto.keys import (
                               ACTION_KEY_TEMPLATE,
                               FUTURES_KEY_TEMPLATE,
                               KEY_PREFIX,
                               OBSERVATION_KEY_TEMPLATE,
                               Stage,
                               action_key,
                               futures_key,
                               liveliness_key,
                               liveliness_selector,
                               observation_key,
                               parse_liveliness_key,
                               stage_key,
)
from geact_proto.pipeline import (
                               ACTION_PATH,
                               ACTION_WAVES,
                               OFF_ACTION_PATH,
                               PIPELINE,
                               WORKER_KINDS,
                               WORKER_STAGES,
                               StageSpec,
                               reads_of,
                               spec_of,
)
from geact_proto.schemas import (
                               DEFAULT_MAX_GUIDANCE,
                               JACOBIANS,
                               ActionChunk,
                               ChunkInfo,
                               DecodeRequest,
                               DecodeResult,
                               EmbodimentInfo,
                               EncodeRequest,
                               EncodeResult,
                               ExecutionState,
                               GroundingRequest,
                               GroundingResult,
                               IdmRequest,
                               IdmResult,
                               Metadata,
                               Observation,
                               PlanRequest,
                               PlanResult,
                               PredictedFrames,
                               StageRequest,
                               StageResult,
                               WireError,
                               WireModel,
                               error_packb,
                               is_error_reply,
                               raise_if_error,
)
from geact_proto.stats import percentiles

__all__ = [
    # errors
    "CodecError", "ErrorCode", "ErrorEnvelope", "InternalError", "MethodNotAllowed", "NotFound", "PayloadTooLarge",
    "ProtocolError", "ProtocolMismatch", "RequestTimeout", "StageTimeout", "StageUnavailable", "Unauthenticated",
    "UnsupportedMedia", "ValidationFailure", "error_from_envelope",
    # constants
    "CHUNK_SPAN", "CONTROL_HZ", "DENSE_ACTIONS", "DENSE_KEYFRAME_OFFSETS", "DENSE_KEYFRAMES", "DT", "EXECUTE_N",
    "IMAGE_SIZE", "KEYFRAME_STRIDE", "MAX_ACTION_DIM", "MAX_IMAGE_SIDE", "MAX_INSTRUCTION_CHARS", "PREDICTED_FRAMES",
    "PROTOCOL_VERSION", "SPARSE_ACTION_ROWS", "SPARSE_ACTIONS",
    # codec
    "ARRAY_EXT_CODE", "DEFAULT_MAX_BYTES", "DTYPE_NAMES", "decode_array", "encode_array", "packb", "unpackb",
    # embodiments
    "EMBODIMENT_REGISTRY", "EMBODIMENTS", "Embodiment", "embodiment_names", "get_embodiment", "pad_to_model",
    "unpad",
    # images
    "letterbox",
    # keys
    "ACTION_KEY_TEMPLATE", "FUTURES_KEY_TEMPLATE", "KEY_PREFIX", "OBSERVATION_KEY_TEMPLATE", "Stage", "action_key",
    "futures_key", "liveliness_key", "liveliness_selector", "observation_key", "parse_liveliness_key", "stage_key",
    # pipeline (the stage table) and the chunk its results make
    "ACTION_PATH", "ACTION_WAVES", "OFF_ACTION_PATH", "PIPELINE", "WORKER_KINDS", "WORKER_STAGES", "StageSpec",
    "reads_of", "spec_of", "ChunkSchedule", "assemble_chunk",
    # schemas
    "ActionChunk", "PredictedFrames", "ChunkInfo", "DEFAULT_MAX_GUIDANCE", "JACOBIANS", "DecodeRequest", "DecodeResult",
    "EmbodimentInfo", "EncodeRequest", "EncodeResult", "ExecutionState", "GroundingRequest", "GroundingResult",
    "IdmRequest", "IdmResult", "Metadata", "Observation",
    "PlanRequest", "PlanResult", "StageRequest", "StageResult", "WireError", "WireModel", "error_packb",
    "is_error_reply", "raise_if_error",
    # stats
    "percentiles",
]
