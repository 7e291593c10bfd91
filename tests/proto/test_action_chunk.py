"""ActionChunk: JSON and msgpack round trips, construction checks, and validate_for."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from geact_proto import (
    DENSE_ACTIONS,
    DT,
    EXECUTE_N,
    PROTOCOL_VERSION,
    SPARSE_ACTIONS,
    ActionChunk,
    ErrorCode,
    ValidationFailure,
    get_embodiment,
)

from tests.fixtures.messages import image


def chunk_kwargs(dof: int = 14, **overrides: Any) -> dict[str, Any]:
    rng = np.random.default_rng(dof)
    kwargs: dict[str, Any] = dict(
        actions=rng.standard_normal((DENSE_ACTIONS, dof)).astype(np.float32),
        sparse_actions=rng.standard_normal((SPARSE_ACTIONS, dof)).astype(np.float32),
        chunk_id="c-1", timing_ms={"total": 41.5, "grounding": 10.0}, model="debug", robot_id="arm-2")
    kwargs.update(overrides)
    return kwargs


def failure(**overrides: Any) -> ValidationFailure:
    with pytest.raises(ValidationFailure) as info:
        ActionChunk(**chunk_kwargs(**overrides))
    return info.value


def test_defaults() -> None:
    chunk = ActionChunk(**chunk_kwargs(robot_id=None))
    assert chunk.execute_n == EXECUTE_N == 30 and chunk.dt == DT and chunk.protocol == PROTOCOL_VERSION
    assert chunk.robot_id is None and chunk.future_frames is None
    assert chunk.to_execute.shape == (30, 14) and chunk.dof == 14
    assert ActionChunk(**{k: v for k, v in chunk_kwargs().items() if k != "chunk_id"}).chunk_id


def test_json_round_trip_is_exact(embodiment: str) -> None:
    chunk = ActionChunk(**chunk_kwargs(get_embodiment(embodiment).dof))
    text = json.dumps(chunk.to_json_dict())
    back = ActionChunk.from_json_dict(json.loads(text))
    assert back == chunk and back.actions.dtype == np.float32
    back.validate_for(embodiment)


def test_json_frames_only_when_already_encoded() -> None:
    arrays = ActionChunk(**chunk_kwargs(future_frames={"top": [image()]}))
    assert "future_frames" not in arrays.to_json_dict()
    assert isinstance(arrays.to_wire()["future_frames"]["top"][0], np.ndarray)
    encoded = ActionChunk(**chunk_kwargs(future_frames={"top": ["iVBORw0KGgo="]}))
    assert encoded.to_json_dict()["future_frames"] == {"top": ["iVBORw0KGgo="]}
    assert ActionChunk.unpackb(arrays.packb()) == arrays


def test_validate_for_every_embodiment(embodiment: str) -> None:
    emb = get_embodiment(embodiment)
    chunk = ActionChunk(**chunk_kwargs(emb.dof, future_frames={emb.views[0]: [image()]}))
    assert chunk.validate_for(embodiment) is chunk
    for other in ("aloha", "g1-op", "g2-90d"):
        if get_embodiment(other).dof != emb.dof:
            with pytest.raises(ValidationFailure) as info:
                chunk.validate_for(other)
            assert info.value.field == "actions"
            want = f"float32 array of shape (52, {get_embodiment(other).dof}) for {other}"
            assert info.value.envelope.expected == want
            assert info.value.envelope.received == f"float32 array of shape (52, {emb.dof})"


def test_validate_for_rejects_short_chunks_and_foreign_views() -> None:
    short = ActionChunk(**chunk_kwargs(actions=np.zeros((50, 14), np.float32)))  # legal, but not for a robot
    with pytest.raises(ValidationFailure) as info:
        short.validate_for("aloha")
    assert info.value.field == "actions" and info.value.envelope.received == "float32 array of shape (50, 14)"
    with pytest.raises(ValidationFailure) as info:
        ActionChunk(**chunk_kwargs(sparse_actions=np.zeros((3, 14)))).validate_for("aloha")
    assert info.value.field == "sparse_actions"
    with pytest.raises(ValidationFailure) as info:
        ActionChunk(**chunk_kwargs(future_frames={"head": [image()]})).validate_for("aloha")
    assert info.value.field == "future_frames.head"
    with pytest.raises(ValidationFailure) as info:
        ActionChunk(**chunk_kwargs()).validate_for("alohaa")
    assert info.value.envelope.code is ErrorCode.UNKNOWN_EMBODIMENT


def test_construction_checks() -> None:
    err = failure(actions=np.zeros(14))
    assert err.field == "actions" and err.envelope.received == "float64 array of shape (14,)"
    bad = np.zeros((52, 14), np.float32)
    bad[7, 1] = np.nan
    assert failure(actions=bad).field == "actions[7][1]"
    err = failure(sparse_actions=np.zeros((2, 16)))
    assert err.field == "sparse_actions" and "(k, 14)" in err.envelope.expected
    assert failure(actions=np.zeros((52, 33))).field == "actions"
    assert failure(actions=[["a"] * 14] * 52).field == "actions"
    for n in (0, 53, True, 2.5):
        assert failure(execute_n=n).field == "execute_n"
    assert failure(actions=np.zeros((20, 14))).field == "execute_n"  # 30 > 20 actions sent
    for dt in (0, -0.1, float("nan"), "fast"):
        assert failure(dt=dt).field == "dt"
    err = failure(timing_ms={"plan": 1.0})
    assert err.field == "timing_ms.total" and "'total'" in err.envelope.expected
    assert failure(timing_ms={"total": float("inf")}).field == "timing_ms.total"
    err = failure(protocol="geact.v2")
    assert err.field == "protocol" and err.envelope.code is ErrorCode.PROTOCOL_MISMATCH
    assert failure(robot_id="a/b").field == "robot_id"
    assert failure(future_frames={"top": [np.zeros((4, 4), np.uint8)]}).field == "future_frames.top[0]"
    assert failure(future_frames={"top": image()}).field == "future_frames"


@pytest.mark.parametrize("bad", ["", "a/b", "x" * 65, 7, None])
def test_chunk_id_is_checked_like_the_predicted_frames_one(bad: Any) -> None:
    """The id names GET /futures/{chunk_id}: a chunk and its PredictedFrames share one check."""
    from geact_proto.schemas.futures import PredictedFrames

    err = failure(chunk_id=bad)
    assert err.field == "chunk_id"
    with pytest.raises(ValidationFailure) as info:
        PredictedFrames(chunk_id=bad, frames={"top": [image()]}, timing_ms={"decode": 1.0, "total": 2.0})
    assert info.value.field == "chunk_id"
