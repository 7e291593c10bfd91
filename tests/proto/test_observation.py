"""Observation: the trust-boundary message; each bad input names field, expected and received."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from geact_proto import MAX_INSTRUCTION_CHARS, ErrorCode, Observation, ValidationFailure, get_embodiment

from tests.fixtures.messages import image, observation_kwargs


def failure(base: str = "aloha", /, **overrides: Any) -> ValidationFailure:
    """Build a valid observation for `base`, apply `overrides`, and return the failure."""
    with pytest.raises(ValidationFailure) as info:
        Observation(**observation_kwargs(base, **overrides))
    return info.value


def test_valid_observation(embodiment: str) -> None:
    emb = get_embodiment(embodiment)
    kwargs = observation_kwargs(embodiment)
    # views sent in reverse come back in the embodiment's slot order
    kwargs["images"] = dict(reversed(list(kwargs["images"].items())))
    obs = Observation(**kwargs)
    assert list(obs.images) == list(emb.views)
    assert obs.head_view == emb.views[0]
    assert obs.stacked_images().shape == (len(emb.views), 256, 384, 3)
    assert obs.state.dtype == np.float32


def test_state_accepts_lists_and_casts(embodiment: str) -> None:
    dof = get_embodiment(embodiment).dof
    obs = Observation(**observation_kwargs(embodiment, state=[0, 1.5] + [0.0] * (dof - 2)))
    assert obs.state.dtype == np.float32 and obs.state[1] == 1.5
    obs = Observation(**observation_kwargs(embodiment, state=np.arange(dof, dtype=np.float64)))
    assert obs.state.dtype == np.float32


def test_unknown_embodiment_suggests_closest() -> None:
    err = failure("aloha", embodiment="alhoa")
    assert err.field == "embodiment" and err.envelope.code is ErrorCode.UNKNOWN_EMBODIMENT
    assert err.envelope.expected == "one of ['aloha', 'g1-op', 'g2-90d']"
    assert err.envelope.received == "alhoa"
    assert "did you mean 'aloha'?" in str(err)
    assert "did you mean 'g2-90d'?" in str(failure("g2-90d", embodiment="g2_90d"))


def test_missing_view(embodiment: str) -> None:
    emb = get_embodiment(embodiment)
    images = observation_kwargs(embodiment)["images"]
    del images[emb.views[1]]
    err = failure(embodiment, images=images)
    assert err.field == f"images.{emb.views[1]}"
    assert str(list(emb.views)) in err.envelope.expected
    assert "missing" in err.envelope.received


def test_extra_view(embodiment: str) -> None:
    images = observation_kwargs(embodiment)["images"]
    images["front"] = image()
    err = failure(embodiment, images=images)
    assert err.field == "images.front"
    assert str(list(get_embodiment(embodiment).views)) in err.envelope.expected
    assert "extra view 'front'" in err.envelope.received


@pytest.mark.parametrize("bad, received", [
    (np.zeros((10, 10, 3), np.float32), "float32 array of shape (10, 10, 3)"),
    (np.zeros((256, 384, 3), np.float32), "float32 array of shape (256, 384, 3)"),
    (np.zeros((256, 384), np.uint8), "uint8 array of shape (256, 384)"),
    (np.zeros((256, 384, 4), np.uint8), "uint8 array of shape (256, 384, 4)"),
    (np.zeros((0, 384, 3), np.uint8), "uint8 array of shape (0, 384, 3)"),
    (np.zeros((2049, 8, 3), np.uint8), "uint8 array of shape (2049, 8, 3)"),
    ([[0, 0, 0]], "list of length 1"),
])
def test_bad_image(embodiment: str, bad: Any, received: str) -> None:
    view = get_embodiment(embodiment).views[0]
    images = observation_kwargs(embodiment)["images"]
    images[view] = bad
    err = failure(embodiment, images=images)
    assert err.field == f"images.{view}"
    assert err.envelope.expected == "uint8 array of shape (H, W, 3), 1 <= H, W <= 2048 (letterboxed to 256x384)"
    assert err.envelope.received == received


@pytest.mark.parametrize("shape", [(480, 640), (240, 320), (384, 256), (1, 1), (2048, 2048)])
def test_any_size_is_letterboxed_to_the_model_size(shape: tuple[int, int]) -> None:
    """The Observation holds what the model sees: geact_proto.letterbox of what was sent, the policy
    training applies too (tests/proto/test_images.py checks the policy itself)."""
    from geact_proto import letterbox

    sent = np.random.default_rng(sum(shape)).integers(0, 256, (*shape, 3), dtype=np.uint8)
    obs = Observation(**observation_kwargs(images={v: sent for v in get_embodiment("aloha").views}))
    assert all(np.array_equal(img, letterbox(sent)) and img.shape == (256, 384, 3) for img in obs.images.values())


def test_a_model_sized_image_is_kept_as_sent() -> None:
    sent = image(5)
    obs = Observation(**observation_kwargs(images={v: sent for v in get_embodiment("aloha").views}))
    assert obs.images["top"] is sent


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_state(embodiment: str, value: float) -> None:
    state = np.zeros(get_embodiment(embodiment).dof, np.float32)
    state[3] = value
    err = failure(embodiment, state=state)
    assert err.field == "state[3]"
    assert err.envelope.expected == "a finite float"
    assert err.envelope.received == repr(float(value))


def test_state_overflowing_float32_is_caught() -> None:
    err = failure(state=[0.0, 1e39] + [0.0] * 12)
    assert err.field == "state[1]" and err.envelope.received == "inf"


@pytest.mark.parametrize("delta", [-1, 1, 18])
def test_wrong_length_state(embodiment: str, delta: int) -> None:
    dof = get_embodiment(embodiment).dof
    err = failure(embodiment, state=[0.0] * (dof + delta))
    assert err.field == "state"
    assert err.envelope.expected == f"{dof} floats for {embodiment}"
    assert err.envelope.received == f"{dof + delta} floats"


@pytest.mark.parametrize("bad, received", [
    ([["1"], ["2"]], "list of length 2"), ("0.0", "'0.0'"), (np.zeros((2, 7)), "float64 array of shape (2, 7)"),
    (["1.0"] * 14, "list of length 14"), ([True] * 14, "list of length 14"),
])
def test_non_numeric_state(bad: Any, received: str) -> None:
    err = failure(state=bad)
    assert err.field == "state" and err.envelope.received == received


@pytest.mark.parametrize("text, received", [("", "''"), ("   \n", "'   \\n'"), (None, "None"),
                                            ("x" * (MAX_INSTRUCTION_CHARS + 1),
                                             f"{MAX_INSTRUCTION_CHARS + 1} characters")])
def test_bad_instruction(text: Any, received: str) -> None:
    err = failure(instruction=text)
    assert err.field == "instruction"
    assert err.envelope.expected == f"a non-empty instruction of at most {MAX_INSTRUCTION_CHARS} characters"
    assert err.envelope.received == received


def test_instruction_at_limit_is_fine() -> None:
    assert Observation(**observation_kwargs(instruction="x" * MAX_INSTRUCTION_CHARS))


@pytest.mark.parametrize("rid", ["", "a/b", "a b", "*", "r$", "x" * 65, "ünï", 5])
def test_bad_robot_id(rid: Any) -> None:
    err = failure(robot_id=rid)
    assert err.field == "robot_id"
    assert err.envelope.expected == "1-64 characters of [A-Za-z0-9_-]"
    assert err.envelope.received == repr(rid)


def test_round_trip_keeps_every_field(embodiment: str) -> None:
    obs = Observation(**observation_kwargs(embodiment))
    back = Observation.unpackb(obs.packb())
    assert back.embodiment == obs.embodiment and back.instruction == obs.instruction
    assert back.robot_id == obs.robot_id
    np.testing.assert_array_equal(back.state, obs.state)
    for view in obs.images:
        np.testing.assert_array_equal(back.images[view], obs.images[view])
