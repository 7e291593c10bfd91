"""geact_proto's HttpPolicyClient against the stand-in server process: typed errors, which failures
are retried (connection establishment only) and which are not (a slow server)."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from geact_proto import ActionChunk, Observation, ProtocolError, StageTimeout, StageUnavailable, ValidationFailure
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
        chunk = c.act(_obs(), return_future=True)
        assert chunk.future_frames is None  # the frames follow the chunk, by its id
        got = c.futures(chunk.chunk_id)  # PNG bytes decoded to arrays
        assert got.chunk_id == chunk.chunk_id and got.frames["top"][0].shape == (256, 384, 3)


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


def test_server_down_retries_the_connection_then_says_so(dead_url):
    c = HttpPolicyClient(dead_url, timeout=1, retries=2)
    t = time.perf_counter()
    with pytest.raises(ServerUnreachable, match=r"3 connection attempt\(s\).*is the gateway running") as ei:
        c.act(_obs())
    # httpx's transport sleeps 0 s then 0.5 s between the three refused attempts: a lower bound
    # only (load makes it later, never earlier), the attempts themselves are counted in the message.
    assert time.perf_counter() - t >= 0.5
    assert dead_url in str(ei.value) and isinstance(ei.value, ProtocolError)
    assert ei.value.envelope.code == StageUnavailable.code
    assert ei.value.sent is False  # refused: nothing reached a server, a retry cannot act twice


def test_slow_server_times_out_once_not_retried(standin):
    """A server that accepted the request and is slow costs one timeout, never (retries + 1):
    the control loop, not the client, decides to ask again (with a fresh observation)."""
    url = standin("slow", delay=30.0)  # a reply only a client without its 0.5 s timeout would wait for
    with HttpPolicyClient(url, timeout=0.5, retries=3) as c:
        with pytest.raises(ServerUnreachable, match="timed out.*not retried") as ei:
            c.act(_obs())
        assert ei.value.envelope.code == StageTimeout.code
        assert ei.value.sent is True and ei.value.__cause__ is not None  # it may have been served
    # The server counts each POST /act as it arrives: one, where a retried read timeout makes four.
    assert httpx.get(f"{url}/requests", timeout=10).json() == {"act": 1}


def test_client_arguments_are_checked():
    for kw, field in ((dict(timeout=0), "timeout"), (dict(retries=-1), "retries"), (dict(retries=True), "retries"),
                      (dict(connect_timeout=0), "connect_timeout")):
        with pytest.raises(ValidationFailure) as ei:
            HttpPolicyClient("http://127.0.0.1:1", **kw)
        assert ei.value.field == field


def test_geact_proto_does_not_import_httpx():
    import subprocess
    import sys
    code = "import geact_proto, geact_proto.client, sys; assert 'httpx' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
