"""The OpenAPI description of POST /act, generated from geact_proto's constants and embodiment
registry, so the document a client reads (and schemathesis fuzzes from, tests/services/
test_hostile_http.py) cannot drift from what the gateway checks. The route reads the body itself
(request.py: JSON or msgpack, images decoded off the event loop), so FastAPI cannot derive this
schema from a model: it is written here, once.
"""

from __future__ import annotations

from typing import Any

from geact_proto import (
    DENSE_ACTIONS,
    EMBODIMENT_REGISTRY,
    EMBODIMENTS,
    IMAGE_SIZE,
    MAX_ACTION_DIM,
    MAX_IMAGE_SIDE,
    MAX_INSTRUCTION_CHARS,
    SPARSE_ACTIONS,
    Observation,
)
from geact_proto.keys import ROBOT_ID_RE
from geact_proto.schemas.execution import DEFAULT_MAX_GUIDANCE, JACOBIANS, MAX_DELAY, MAX_GUIDANCE, ExecutionState

from services.gateway.openapi_chunk import chunk_responses
from services.gateway.request import FIELDS, MSGPACK, ActRequest

H, W = IMAGE_SIZE
EXAMPLE = EMBODIMENT_REGISTRY[EMBODIMENTS[0]]  # the embodiment the examples are written for
VIEWS = "; ".join(f"{e.name}: {', '.join(e.views)}" for e in EMBODIMENT_REGISTRY.values())
DOFS = ", ".join(f"{e.name} {e.dof}" for e in EMBODIMENT_REGISTRY.values())

ACT_SUMMARY = f"Observation -> action chunk ({DENSE_ACTIONS} dense + {SPARSE_ACTIONS} sparse actions)"


def _execution_schema() -> dict[str, Any]:
    """geact_proto.ExecutionState: real-time chunking (docs/serving.md, "Real-time chunking")."""
    row = {"type": "array", "items": {"type": "number"}, "minItems": 1, "maxItems": MAX_ACTION_DIM}
    properties = {
        "remaining_actions": {"type": "array", "items": row, "minItems": 1, "maxItems": DENSE_ACTIONS,
                              "description": "the rows of the chunk being executed that had not run when this "
                                             "observation was taken (absolute joint targets, the embodiment's dof "
                                             "columns); row i is due when row i of the new chunk is"},
        "delay_steps": {"type": "integer", "minimum": 0, "maximum": MAX_DELAY,
                        "description": "d: how many of them will run before the new chunk applies (at most their "
                                       "count); the new chunk's first d rows are frozen to them"},
        "max_guidance": {"type": "number", "minimum": 0, "maximum": MAX_GUIDANCE, "default": DEFAULT_MAX_GUIDANCE,
                         "description": "beta, the clip of the guidance weight; 0 samples as without execution"},
        "execution_horizon": {"type": ["integer", "null"], "minimum": 1, "maximum": DENSE_ACTIONS, "default": None,
                              "description": f"s: rows from {DENSE_ACTIONS} - s on are free; default "
                                             f"{DENSE_ACTIONS} - len(remaining_actions)"},
        "prev_chunk_id": {"type": ["string", "null"], "minLength": 1, "maxLength": 64, "default": None,
                          "description": "the chunk_id of the chunk being executed"},
        "jacobian": {"type": "string", "enum": list(JACOBIANS), "default": "vjp",
                     "description": "the guidance's Jacobian: vjp through the flow (the paper's Algorithm 1) or "
                                    "identity (no backward pass; pins the frozen rows on a flow that depends weakly "
                                    "on its noised input, docs/serving.md)"},
    }
    assert set(properties) == set(ExecutionState.model_fields), set(properties) ^ set(ExecutionState.model_fields)
    return {"type": ["object", "null"], "required": ["remaining_actions", "delay_steps"],
            "additionalProperties": False, "properties": properties, "default": None,
            "description": "optional, for a robot executing chunks asynchronously: the chunk it is executing, so "
                           "the new chunk continues it (real-time chunking, arXiv 2506.07339); without it the "
                           "chunk is the one served before"}


def _json_schema() -> dict[str, Any]:
    properties = {
        "embodiment": {"type": "string", "enum": list(EMBODIMENTS), "example": EXAMPLE.name,
                       "description": "a registered embodiment that the loaded model serves (GET /metadata "
                                      "embodiments; another one is refused with 422 naming this field)"},
        "instruction": {"type": "string", "minLength": 1, "maxLength": MAX_INSTRUCTION_CHARS},
        "images": {"type": "object",
                   "description": f"view name -> base64 JPEG or PNG, one per view of the embodiment ({VIEWS}; "
                                  f"GET /metadata), any size up to {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE} (HxW): "
                                  f"resized with the aspect ratio kept, then zero-padded to {H}x{W}; a {H}x{W} "
                                  "image is used as it is",
                   "propertyNames": {"enum": sorted({v for e in EMBODIMENT_REGISTRY.values() for v in e.views})},
                   "additionalProperties": {"type": "string", "format": "byte"}},
        "state": {"type": "array", "items": {"type": "number"}, "minItems": 1, "maxItems": MAX_ACTION_DIM,
                  "description": f"proprio: the embodiment's dof finite floats ({DOFS}), in GET /metadata's "
                                 "joint_names order and joint_units",
                  "example": [0.0] * EXAMPLE.dof},
        "robot_id": {"type": "string", "default": Observation.model_fields["robot_id"].default,
                     "pattern": f"^{ROBOT_ID_RE.pattern}$"},
        "return_future": {"type": "boolean", "default": ActRequest.return_future},
        "execution": _execution_schema(),
    }
    # The parser (request.py:from_document) is what accepts or refuses a field: one list for both.
    assert tuple(properties) == FIELDS, (tuple(properties), FIELDS)
    return {"type": "object", "required": ["embodiment", "instruction", "images", "state"],
            "additionalProperties": False, "properties": properties}


ACT_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": _json_schema()},
            MSGPACK: {"schema": {"type": "string", "format": "binary",
                                 "description": "the same fields; images as JPEG/PNG bytes or uint8 [H, W, 3] "
                                                f"arrays (H, W <= {MAX_IMAGE_SIDE}) in the geact tensor codec"}},
        },
    },
    "responses": {"200": chunk_responses(MSGPACK),
                  "401": {"description": "missing/wrong bearer token"},
                  "408": {"description": "the body did not arrive within the body timeout (slow client)"},
                  "413": {"description": "body over the cap"},
                  "415": {"description": "content type is neither JSON nor msgpack"},
                  "422": {"description": "a field is wrong; the envelope names it"},
                  "503": {"description": "a stage has no live worker or timed out; the envelope names it"}},
}
