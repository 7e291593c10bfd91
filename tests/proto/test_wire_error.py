"""The error envelope survives a hop: a worker's error is re-raised on the client, typed."""

from __future__ import annotations

import numpy as np
import pytest

import geact_proto as gp
from geact_proto import (
    CodecError,
    ErrorCode,
    PlanResult,
    ProtocolError,
    StageTimeout,
    StageUnavailable,
    ValidationFailure,
    WireError,
    error_packb,
    is_error_reply,
    raise_if_error,
    unpackb,
)


def test_validation_failure_round_trips_with_fields() -> None:
    with pytest.raises(ValidationFailure) as info:
        gp.get_embodiment("alhoa")
    data = error_packb(info.value, stage="idm")
    reply = unpackb(data)
    assert is_error_reply(reply)
    with pytest.raises(ValidationFailure) as back:
        raise_if_error(reply)
    env = back.value.envelope
    assert str(back.value) == str(info.value)  # the client raises with the worker's message
    assert env.code is ErrorCode.UNKNOWN_EMBODIMENT and env.field == "embodiment" and env.stage == "idm"
    assert env.received == "alhoa" and env.expected == info.value.envelope.expected


@pytest.mark.parametrize("cls", [StageTimeout, StageUnavailable, gp.Unauthenticated, gp.ProtocolMismatch,
                                 gp.UnsupportedMedia, gp.InternalError, gp.PayloadTooLarge])
def test_every_code_rebuilds_its_class(cls: type[ProtocolError]) -> None:
    err = cls("payload", "x", "y") if issubclass(cls, ValidationFailure) else cls("boom", stage="plan")
    with pytest.raises(cls) as back:
        PlanResult.unpackb(error_packb(err))  # any schema's unpackb raises the remote error
    assert back.value.envelope == err.envelope


def test_codec_error_rebuilds_as_validation_failure() -> None:
    with pytest.raises(CodecError) as info:
        unpackb(b"\xc1")
    with pytest.raises(ValidationFailure) as back:
        raise_if_error(unpackb(error_packb(info.value)))
    assert back.value.field == "payload"


def test_plain_exception_becomes_internal() -> None:
    reply = WireError.unpackb(error_packb(RuntimeError("cuda oom"), stage="plan"))
    assert reply.error.code is ErrorCode.INTERNAL and reply.error.message == "RuntimeError: cuda oom"
    assert isinstance(reply.to_exception(), gp.InternalError)


def test_unknown_code_keeps_message() -> None:
    with pytest.raises(ProtocolError) as info:
        raise_if_error({"error": {"code": "from_the_future", "message": "try v2", "stage": "plan"}})
    assert str(info.value) == "try v2" and info.value.envelope.stage == "plan"


def test_non_errors_pass_through() -> None:
    for obj in ({"future": np.zeros(1)}, {"error": "text", "other": 1}, [1], None):
        assert raise_if_error(obj) is obj
    assert not is_error_reply({"error": "just a string"})
