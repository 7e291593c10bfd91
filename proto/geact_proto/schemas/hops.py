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

from typing import Any, Optional

import numpy as np
from pydantic import Field, field_validator, model_validator

from geact_proto.constants import DENSE_ACTIONS, PREDICTED_FRAMES, SPARSE_ACTIONS
from geact_proto.embodiments import Embodiment, get_embodiment
from geact_proto.errors import ValidationFailure
from geact_proto.schemas._arrays import describe, match_shape, require_array, require_finite
from geact_proto.schemas._base import WireModel, check_request_id, new_request_id
from geact_proto.schemas._fields import (
    check_instruction,
    check_seed,
    check_state_dof,
    check_timings,
    coerce_actions,
    coerce_state,
)

LATENT = ("V", 1, "N", "C")
FUTURE = ("V", PREDICTED_FRAMES, "N", "C")
HIDDEN = ("L+1", "S", "d")


class StageRequest(WireModel):
    request_id: str = Field(default_factory=new_request_id)

    @field_validator("request_id", mode="before")
    @classmethod
    def _request_id(cls, v: Any) -> str:
        return check_request_id(v)


class StageResult(WireModel):
    timing_ms: dict[str, float] = Field(default_factory=dict)

    @field_validator("timing_ms", mode="before")
    @classmethod
    def _timing(cls, v: Any) -> dict[str, float]:
        return check_timings(v, require_total=False)


def _check_states_mask(states: np.ndarray, mask: np.ndarray) -> None:
    bound = match_shape(states, "states", HIDDEN, kind="float")
    match_shape(mask, "mask", ("S",), kind="bool", bound=bound)


# --------------------------------------------------------------------------- grounding

class GroundingRequest(StageRequest):
    instruction: str
    image: np.ndarray  # uint8 [H, W, 3], the embodiment's head view

    @field_validator("instruction", mode="before")
    @classmethod
    def _instruction(cls, v: Any) -> str:
        return check_instruction(v)

    @field_validator("image", mode="before")
    @classmethod
    def _image(cls, v: Any) -> np.ndarray:
        return require_array(v, "image", kind="uint8", pattern=("H", "W", 3))


class GroundingResult(StageResult):
    states: np.ndarray  # [L+1, S, d] any float dtype (bf16 saves half the bytes)
    mask: np.ndarray  # bool [S]: True on real text-span tokens

    @field_validator("states", mode="before")
    @classmethod
    def _states(cls, v: Any) -> np.ndarray:
        return require_array(v, "states", kind="float", pattern=HIDDEN)

    @field_validator("mask", mode="before")
    @classmethod
    def _mask(cls, v: Any) -> np.ndarray:
        return require_array(v, "mask", kind="bool", pattern=("S",))

    @model_validator(mode="after")
    def _consistent(self) -> "GroundingResult":
        _check_states_mask(self.states, self.mask)
        return self


# --------------------------------------------------------------------------- encode / decode

class EncodeRequest(StageRequest):
    images: np.ndarray  # uint8 [V, H, W, 3] in view-slot order

    @field_validator("images", mode="before")
    @classmethod
    def _images(cls, v: Any) -> np.ndarray:
        return require_array(v, "images", kind="uint8", pattern=("V", "H", "W", 3))


class EncodeResult(StageResult):
    latents: np.ndarray  # [V, 1, N, C]: the conditioning frame of each view

    @field_validator("latents", mode="before")
    @classmethod
    def _latents(cls, v: Any) -> np.ndarray:
        return require_array(v, "latents", kind="float", pattern=LATENT)


class DecodeRequest(StageRequest):
    latents: np.ndarray  # [..., N, C]

    @field_validator("latents", mode="before")
    @classmethod
    def _latents(cls, v: Any) -> np.ndarray:
        return require_array(v, "latents", kind="float", pattern=(..., "N", "C"))


class DecodeResult(StageResult):
    frames: np.ndarray  # uint8 [..., H, W, 3]

    @field_validator("frames", mode="before")
    @classmethod
    def _frames(cls, v: Any) -> np.ndarray:
        return require_array(v, "frames", kind="uint8", pattern=(..., "H", "W", 3))


# --------------------------------------------------------------------------- plan (SVP)

class PlanRequest(StageRequest):
    latents: np.ndarray  # [V, 1, N, C]
    states: np.ndarray  # [L+1, S, d]
    mask: np.ndarray  # bool [S]
    seed: Optional[int] = None  # fixes the one-step noise, for reproducible plans

    @field_validator("latents", mode="before")
    @classmethod
    def _latents(cls, v: Any) -> np.ndarray:
        return require_array(v, "latents", kind="float", pattern=LATENT)

    @field_validator("states", mode="before")
    @classmethod
    def _states(cls, v: Any) -> np.ndarray:
        return require_array(v, "states", kind="float", pattern=HIDDEN)

    @field_validator("mask", mode="before")
    @classmethod
    def _mask(cls, v: Any) -> np.ndarray:
        return require_array(v, "mask", kind="bool", pattern=("S",))

    @field_validator("seed", mode="before")
    @classmethod
    def _seed(cls, v: Any) -> Optional[int]:
        return check_seed(v)

    @model_validator(mode="after")
    def _consistent(self) -> "PlanRequest":
        _check_states_mask(self.states, self.mask)
        return self


class PlanResult(StageResult):
    future: np.ndarray  # [V, 6, N, C]: 4 dense + 2 sparse predicted frames (eq. 6)

    @field_validator("future", mode="before")
    @classmethod
    def _future(cls, v: Any) -> np.ndarray:
        return require_array(v, "future", kind="float", pattern=FUTURE)


# --------------------------------------------------------------------------- IDM

class IdmRequest(StageRequest):
    """Latents must be finite here (not on the other hops): the IDM's output is the one result
    checked for NaN, so a NaN latent would otherwise surface as an error about `actions`, a
    field the caller never sent. The check costs microseconds at these sizes."""

    embodiment: str
    latents: np.ndarray  # [V, 1, N, C]
    future: np.ndarray  # [V, 6, N, C]
    state: np.ndarray  # float32 [dof], unpadded; the worker pads to 32

    @field_validator("embodiment", mode="before")
    @classmethod
    def _embodiment(cls, v: Any) -> str:
        return get_embodiment(v).name

    @field_validator("latents", mode="before")
    @classmethod
    def _latents(cls, v: Any) -> np.ndarray:
        return require_finite(require_array(v, "latents", kind="float", pattern=LATENT), "latents")

    @field_validator("future", mode="before")
    @classmethod
    def _future(cls, v: Any) -> np.ndarray:
        return require_finite(require_array(v, "future", kind="float", pattern=FUTURE), "future")

    @field_validator("state", mode="before")
    @classmethod
    def _state(cls, v: Any) -> np.ndarray:
        return coerce_state(v)

    @model_validator(mode="after")
    def _consistent(self) -> "IdmRequest":
        emb = self.spec
        # V must be the embodiment's view count: the IDM attends to every slot's tokens.
        bound = match_shape(self.latents, "latents", LATENT, kind="float", bound={"V": len(emb.views)})
        match_shape(self.future, "future", FUTURE, kind="float", bound=bound)
        check_state_dof(self.state, emb)
        return self

    @property
    def spec(self) -> Embodiment:
        return get_embodiment(self.embodiment)


class IdmResult(StageResult):
    actions: np.ndarray  # float32 [52, dof], unpadded joint-space targets
    sparse_actions: np.ndarray  # float32 [2, dof]

    @field_validator("actions", mode="before")
    @classmethod
    def _dense(cls, v: Any) -> np.ndarray:
        return coerce_actions(v, "actions", rows=DENSE_ACTIONS)

    @field_validator("sparse_actions", mode="before")
    @classmethod
    def _sparse(cls, v: Any) -> np.ndarray:
        return coerce_actions(v, "sparse_actions", rows=SPARSE_ACTIONS)

    @model_validator(mode="after")
    def _same_dof(self) -> "IdmResult":
        dof = self.actions.shape[1]
        if self.sparse_actions.shape[1] != dof:
            raise ValidationFailure("sparse_actions",
                                    f"float array of shape ({SPARSE_ACTIONS}, {dof}) (dof of actions)",
                                    describe(self.sparse_actions))
        return self
