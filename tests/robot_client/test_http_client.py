"""geact_proto's HttpPolicyClient against the stand-in server process: typed errors, retries."""

from __future__ import annotations

import time

import numpy as np
import pytest

from geact_proto import (ActionChunk, Observation, ProtocolError, StageTimeout, StageUnavailable,
                         ValidationFailure)
from geact_proto.client import HttpPolicyClient, ServerUnreachable


def _obs() -> Observation:
    img = np.zeros((256, 384, 3), np.uint8)
    return Observation(embodiment="aloha", instruction="pick up the red cube",
                       images={v: img for v in ("top", "left_wrist", "right_wrist")},
                       state=np.arange(14, dtype=np.float32) / 14)


def test_act_metadata_health(standin):
    with HttpPolicyClient(standin("ok"), timeout=5) as c:
        assert c.health() == {"status": "ok"}
        assert c.metadata().model == "standin"
        chunk = c.act(_obs())
        assert isinstance(chunk, ActionChunk)
        chunk.validate_for("aloha")
        np.testing.assert_allclose(chunk.actions[0], np.arange(14) / 14, rtol=1e-6)
        frames = c.act(_obs(), return_future=True).future_frames  # PNG bytes decoded to arrays
        assert frames["top"][0].shape == (256, 384, 3)


def test_error_envelope_raises_typed_errors(standin):
    with HttpPolicyClient(standin("error")) as c:
        with pytest.raises(StageUnavailable, match="no live worker") as ei:
            c.act(_obs())
        assert ei.value.envelope.stage == "svp"
    with HttpPolicyClient(standin("invalid")) as c:
        with pytest.raises(ValidationFailure, match="state"):
            c.act(_obs())


def test_malformed_reply_is_a_validation_failure(standin):
    with HttpPolicyClient(standin("malformed")) as c:
        with pytest.raises(ValidationFailure):
            c.act(_obs())


def test_server_down_retries_then_says_so(dead_url):
    c = HttpPolicyClient(dead_url, timeout=1, retries=2, backoff_s=0.05)
    t = time.perf_counter()
    with pytest.raises(ServerUnreachable, match=r"is the gateway running") as ei:
        c.act(_obs())
    assert time.perf_counter() - t >= 0.05 + 0.1  # two backoffs happened
    assert dead_url in str(ei.value) and isinstance(ei.value, ProtocolError)
    assert ei.value.sent is False  # refused: nothing reached a server, a retry cannot act twice


def test_slow_server_times_out(standin):
    with HttpPolicyClient(standin("slow", delay=2.0), timeout=0.3, retries=0) as c:
        with pytest.raises(ServerUnreachable, match="timed out") as ei:
            c.act(_obs())
        assert ei.value.envelope.code == StageTimeout.code
        assert ei.value.sent is True and ei.value.__cause__ is not None  # it may have been served


def test_geact_proto_does_not_import_httpx():
    import subprocess
    import sys
    code = "import geact_proto, geact_proto.client, sys; assert 'httpx' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
