"""The execution state a robot sends for real-time chunking (geact_proto ExecutionState, the optional
`Observation.execution` and `IdmRequest.execution`): round trips, and every bad field named."""

from __future__ import annotations

import numpy as np
import pytest

from geact_proto import ExecutionState, IdmRequest, Observation, ValidationFailure, packb, unpackb

VIEWS = ("top", "left_wrist", "right_wrist")
REMAINING = np.linspace(-1, 1, 22 * 14, dtype=np.float32).reshape(22, 14)


def _obs(**over) -> Observation:
    fields = dict(embodiment="aloha", instruction="pick up the red cube",
                  images={v: np.zeros((256, 384, 3), np.uint8) for v in VIEWS}, state=np.zeros(14, np.float32))
    fields.update(over)
    return Observation(**fields)


def _ex(**over) -> dict:
    fields = dict(remaining_actions=REMAINING, delay_steps=3)
    fields.update(over)
    return fields


def test_round_trips_msgpack_and_json_lists():
    ex = ExecutionState(**_ex(max_guidance=2.5, execution_horizon=35, prev_chunk_id="abc123", jacobian="identity"))
    assert ex.guided_rows == 52 - 35
    obs = _obs(execution=ex)
    back = Observation.unpackb(obs.packb())
    assert back == obs and isinstance(back.execution, ExecutionState)
    # a JSON body sends nested lists and plain numbers (services/gateway/request.py builds it as is)
    doc = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in ex.to_wire().items()}
    assert _obs(execution=doc).execution == ex
    assert ExecutionState(**_ex()).guided_rows == 22 and ExecutionState(**_ex()).max_guidance == 5.0
    assert ExecutionState(**_ex()).jacobian == "vjp"  # the paper's Algorithm 1 unless asked otherwise


def test_without_it_the_wire_is_unchanged():
    obs = _obs()
    assert obs.execution is None and "execution" not in obs.to_wire()
    assert set(unpackb(obs.packb())) == {"embodiment", "instruction", "images", "state", "robot_id"}


BAD = [
    (dict(delay_steps=52), "execution.delay_steps", "an integer in [0, 51]"),
    (dict(delay_steps=-1), "execution.delay_steps", "an integer in [0, 51]"),
    (dict(delay_steps=2.0), "execution.delay_steps", "an integer in [0, 51]"),
    (dict(delay_steps=True), "execution.delay_steps", "an integer in [0, 51]"),
    (dict(delay_steps=23), "execution.delay_steps", "an integer in [0, 22] (at most the 22 remaining actions)"),
    (dict(max_guidance=-0.5), "execution.max_guidance", "a finite number >= 0"),
    (dict(max_guidance=float("nan")), "execution.max_guidance", "a finite number >= 0"),
    (dict(max_guidance=1e9), "execution.max_guidance", "a finite number in [0, 100]"),
    (dict(execution_horizon=0), "execution.execution_horizon", "an integer in [1, 52]"),
    (dict(execution_horizon=29), "execution.execution_horizon", "an integer in [30, 49]"),
    (dict(execution_horizon=50), "execution.execution_horizon", "an integer in [30, 49]"),
    (dict(prev_chunk_id="a/b"), "execution.prev_chunk_id", "key chunk"),
    (dict(jacobian="none"), "execution.jacobian", "one of ['vjp', 'identity']"),
    (dict(jacobian=1), "execution.jacobian", "one of ['vjp', 'identity']"),
    (dict(remaining_actions=np.zeros((53, 14), np.float32)), "execution.remaining_actions", "1 <= n <= 52"),
    (dict(remaining_actions=np.zeros((0, 14), np.float32)), "execution.remaining_actions", "1 <= n <= 52"),
    (dict(remaining_actions=np.zeros((5, 13), np.float32), delay_steps=1), "execution.remaining_actions",
     "shape (n, 14) for aloha"),
    (dict(remaining_actions=np.full((5, 14), np.inf, np.float32), delay_steps=1),
     "execution.remaining_actions[0][0]", "a finite float"),
    (dict(remaining_actions="rows"), "execution.remaining_actions", "float array"),
    (dict(wrist_force=1.0), "execution.wrist_force", "only the fields of ExecutionState"),
]


@pytest.mark.parametrize(("over", "field", "expected"), BAD, ids=[b[1] + ":" + repr(b[0])[:30] for b in BAD])
def test_each_bad_field_is_named(over, field, expected):
    with pytest.raises(ValidationFailure) as info:
        _obs(execution=_ex(**over))
    env = info.value.envelope
    assert env.field == field and expected in env.expected, env
    assert str(info.value).startswith(f"{field}: expected ")


@pytest.mark.parametrize(("doc", "field"), [({"delay_steps": 1}, "execution.remaining_actions"),
                                            (5, "execution"), ({1: 2}, "execution"), ([REMAINING], "execution")])
def test_a_missing_field_or_a_non_map_is_named(doc, field):
    with pytest.raises(ValidationFailure) as info:
        _obs(execution=doc)
    assert info.value.envelope.field == field


def test_the_idm_hop_carries_it():
    lat = np.zeros((3, 1, 4, 8), np.float32)
    fut = np.zeros((3, 6, 4, 8), np.float32)
    req = IdmRequest(embodiment="aloha", latents=lat, future=fut, state=np.zeros(14, np.float32),
                     execution=_ex())
    assert IdmRequest.unpackb(packb(req.to_wire())) == req
    plain = IdmRequest(embodiment="aloha", latents=lat, future=fut, state=np.zeros(14, np.float32))
    assert "execution" not in plain.to_wire()
    with pytest.raises(ValidationFailure, match="execution.remaining_actions"):
        IdmRequest(embodiment="aloha", latents=lat, future=fut, state=np.zeros(14, np.float32),
                   execution=_ex(remaining_actions=np.zeros((5, 6), np.float32), delay_steps=0))
