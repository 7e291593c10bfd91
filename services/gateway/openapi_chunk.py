"""The OpenAPI description of POST /act's 200 reply: geact_proto.ActionChunk as JSON, and its
msgpack variant. Written by hand for the reason openapi.py gives (the route builds its reply
itself), from the same constants the chunk is checked against, and held to a real served chunk by
tests/services/test_openapi_chunk.py, so a client generated from /openapi.json reads what it gets.
"""

from __future__ import annotations

from typing import Any

from geact_proto import (
    ARRAY_EXT_CODE,
    DENSE_ACTIONS,
    EMBODIMENT_REGISTRY,
    MAX_ACTION_DIM,
    PROTOCOL_VERSION,
    SPARSE_ACTIONS,
    ActionChunk,
)
from geact_proto.keys import ROBOT_ID_RE

DOFS = ", ".join(f"{e.name} {e.dof}" for e in EMBODIMENT_REGISTRY.values())
JOINTS = ("absolute joint targets (never offsets, whatever frame the model was trained in), one column per "
          f"joint of the embodiment in GET /metadata's joint_names order ({DOFS} columns), each in its "
          "joint_units unit (radians for arm joints; aloha's grippers 0 closed to 1 open)")


def _rows(n: int, what: str) -> dict[str, Any]:
    row = {"type": "array", "items": {"type": "number"}, "minItems": 1, "maxItems": MAX_ACTION_DIM}
    return {"type": "array", "items": row, "minItems": n, "maxItems": n, "description": f"{what}: {JOINTS}"}


def chunk_json_schema() -> dict[str, Any]:
    """The JSON body of a 200 (ActionChunk.to_json_dict)."""
    properties = {
        "actions": _rows(DENSE_ACTIONS, f"{DENSE_ACTIONS} dense rows, row k commanded k * dt seconds after the "
                                        "observation"),
        "sparse_actions": _rows(SPARSE_ACTIONS, f"{SPARSE_ACTIONS} sparse rows, later keyframes of the same plan"),
        "execute_n": {"type": "integer", "minimum": 1, "maximum": DENSE_ACTIONS,
                      "description": "run the first execute_n dense rows, then send the next observation (the "
                                     "served model's schedule; GET /metadata chunk.execute_n)"},
        "dt": {"type": "number", "exclusiveMinimum": 0,
               "description": "seconds between consecutive dense rows (GET /metadata chunk.dt)"},
        "chunk_id": {"type": "string", "minLength": 1, "maxLength": 64,
                     "description": "this chunk's id: GET /futures/{chunk_id} with return_future"},
        "timing_ms": {"type": "object", "required": ["total"], "additionalProperties": {"type": "number", "minimum": 0},
                      "description": "milliseconds per stage ({stage}, {stage}.queue, {stage}.hop), parse, and "
                                     "total (body received to reply)"},
        "model": {"type": "string", "description": "the served model's name (GET /metadata model)"},
        "protocol": {"type": "string", "const": PROTOCOL_VERSION, "description": "the wire protocol version"},
        "robot_id": {"type": ["string", "null"], "pattern": f"^{ROBOT_ID_RE.pattern}$",
                     "description": "the request's robot_id (its action key carries the same chunk)"},
        "future_frames": {"type": ["object", "null"], "additionalProperties": {"type": "array",
                                                                              "items": {"type": "string"}},
                          "description": "not sent by this gateway: predicted frames follow at GET "
                                         "/futures/{chunk_id}"},
    }
    # Every field of the chunk is described; a new one fails here until it is.
    assert set(properties) == set(ActionChunk.model_fields), set(properties) ^ set(ActionChunk.model_fields)
    required = [k for k in properties if k != "future_frames"]  # to_json_dict leaves it out
    # Replies may gain fields within geact.v1 (docs/serving.md "Compatibility"): clients ignore them.
    return {"type": "object", "required": required, "additionalProperties": True, "properties": properties}


MSGPACK_DESCRIPTION = (
    "The same fields as the JSON reply in one msgpack map (Accept: application/msgpack; future_frames "
    "is there too, nil); actions and "
    "sparse_actions are float32 [rows, dof] arrays in the geact tensor codec: msgpack ext type "
    f"{ARRAY_EXT_CODE} holding [u8 header length][msgpack [dtype name, shape]][raw little-endian bytes] "
    "(geact_proto.codec; ActionChunk.unpackb decodes it)")


def chunk_responses(msgpack: str) -> dict[str, Any]:
    """The 200 entry of POST /act's `responses`."""
    return {"description": "geact_proto.ActionChunk: " + JOINTS,
            "content": {"application/json": {"schema": chunk_json_schema()},
                        msgpack: {"schema": {"type": "string", "format": "binary",
                                             "description": MSGPACK_DESCRIPTION}}}}
