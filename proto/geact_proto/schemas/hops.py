"""Gateway <-> worker messages, one request/result pair per Stage (keys.Stage).

Shapes follow docs/design.md section 1 (V views, N latent tokens per frame, C latent channels,
L+1 VLM hidden states over S text-span tokens of width d). N, C, L, S, d are bound from the
tensors rather than fixed, so small/debug presets travel the same schema; what is fixed by the
paper (1 conditioning frame, 6 predicted frames, 52 + 2 actions) is enforced.

Inner-hop images are only required to be uint8 [H, W, 3]: the gateway already held the
Observation to IMAGE_SIZE, and a worker's model checks its own input resolution.
Every result carries the worker's own `timing_ms` so the gateway can report per-stage compute
time apart from transport time (docs/design.md section 5.8).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field, model_validator

from geact_proto.constants import PREDICTED_FRAMES, SPARSE_ACTIONS
from geact_proto.embodiments import Embodiment, get_embodiment
from geact_proto.errors import ValidationFailure
from geact_proto.schemas._arrays import describe, match_shape
from geact_proto.schemas._base import WireModel, new_request_id
from geact_proto.schemas._fields import check_state_dof
from geact_proto.schemas._types import (
    Array,
    DenseActions,
    EmbodimentName,
    Instruction,
    RequestId,
    RobotId,
    Seed,
    SparseActions,
    StageTimings,
    State,
)
from geact_proto.schemas.execution import Execution, check_execution_dof

LATENT = ("V", 1, "N", "C")
FUTURE = ("V", PREDICTED_FRAMES, "N", "C")
HIDDEN = ("L+1", "S", "d")

Image = Array("uint8", ("H", "W", 3))
Images = Array("uint8", ("V", "H", "W", 3))  # in view-slot order
DecodedFrames = Array("uint8", (..., "H", "W", 3))
Latents = Array("float", LATENT)  # the conditioning frame of each view
Future = Array("float", FUTURE)  # 4 dense + 2 sparse predicted frames (eq. 6)
FiniteLatents = Array("float", LATENT, finite=True)  # the IDM's inputs (IdmRequest says why)
FiniteFuture = Array("float", FUTURE, finite=True)
AnyLatents = Array("float", (..., "N", "C"))
Hidden = Array("float", HIDDEN)  # any float dtype (bf16 saves half the bytes)
TokenMask = Array("bool", ("S",))  # True on real text-span tokens


class StageRequest(WireModel):
    request_id: RequestId = Field(default_factory=new_request_id)


class StageResult(WireModel):
    timing_ms: StageTimings = Field(default_factory=dict)


def _check_states_mask(states: np.ndarray, mask: np.ndarray) -> None:
    bound = match_shape(states, "states", HIDDEN, kind="float")
    match_shape(mask, "mask", ("S",), kind="bool", bound=bound)


# --------------------------------------------------------------------------- grounding

class GroundingRequest(StageRequest):
    instruction: Instruction
    image: Image  # the embodiment's head view


class GroundingResult(StageResult):
    states: Hidden  # [L+1, S, d]
    mask: TokenMask  # [S]

    @model_validator(mode="after")
    def _consistent(self) -> GroundingResult:
        _check_states_mask(self.states, self.mask)
        return self


# --------------------------------------------------------------------------- encode / decode

class EncodeRequest(StageRequest):
    images: Images  # uint8 [V, H, W, 3]


class EncodeResult(StageResult):
    latents: Latents  # [V, 1, N, C]


class DecodeRequest(StageRequest):
    latents: AnyLatents  # [..., N, C]
    # whose chunk: a newer decode of the same robot replaces one still waiting in the worker's queue
    # (its frames would show a plan the robot has already left; docs/serving.md, "Predicted frames")
    robot_id: RobotId | None = None


class DecodeResult(StageResult):
    frames: DecodedFrames  # uint8 [..., H, W, 3]


# --------------------------------------------------------------------------- plan (SVP)

class PlanRequest(StageRequest):
    latents: Latents  # [V, 1, N, C]
    states: Hidden  # [L+1, S, d]
    mask: TokenMask  # [S]
    seed: Seed = None  # fixes the one-step noise, for reproducible plans

    @model_validator(mode="after")
    def _consistent(self) -> PlanRequest:
        _check_states_mask(self.states, self.mask)
        return self


class PlanResult(StageResult):
    future: Future  # [V, 6, N, C]


# --------------------------------------------------------------------------- IDM

class IdmRequest(StageRequest):
    """Latents must be finite here (not on the other hops): the IDM's output is the one result
    checked for NaN, so a NaN latent would otherwise surface as an error about `actions`, a
    field the caller never sent. The check costs microseconds at these sizes."""

    embodiment: EmbodimentName
    latents: FiniteLatents  # [V, 1, N, C]
    future: FiniteFuture  # [V, 6, N, C]
    state: State  # float32 [dof], unpadded; the worker pads to 32
    execution: Execution = None  # the robot's chunk in flight: sample with real-time chunking (Observation's)

    @model_validator(mode="after")
    def _consistent(self) -> IdmRequest:
        emb = self.spec
        # V must be the embodiment's view count: the IDM attends to every slot's tokens.
        bound = match_shape(self.latents, "latents", LATENT, kind="float", bound={"V": len(emb.views)})
        match_shape(self.future, "future", FUTURE, kind="float", bound=bound)
        check_state_dof(self.state, emb)
        check_execution_dof(self.execution, emb.dof, emb.name)
        return self

    def to_wire(self) -> dict[str, Any]:
        out = super().to_wire()
        if self.execution is None:
            del out["execution"]  # the request of a plain chunk is the one a worker before RTC reads
        return out

    @property
    def spec(self) -> Embodiment:
        return get_embodiment(self.embodiment)


class IdmResult(StageResult):
    actions: DenseActions  # float32 [52, dof], unpadded joint-space targets
    sparse_actions: SparseActions  # float32 [2, dof]

    @model_validator(mode="after")
    def _same_dof(self) -> IdmResult:
        dof = self.actions.shape[1]
        if self.sparse_actions.shape[1] != dof:
            raise ValidationFailure("sparse_actions",
                                    f"float array of shape ({SPARSE_ACTIONS}, {dof}) (dof of actions)",
                                    describe(self.sparse_actions))
        return self
