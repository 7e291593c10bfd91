"""Every malformed /act request is a 4xx whose envelope names the field; no input gives a 500.

No workers run here: validation happens before any stage is called, and the one request that
gets past it shows the no-worker path (503 naming a stage, at once).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from geact_proto import packb
from geact_proto.zconfig import ZenohSettings

from services.gateway import GatewaySettings, create_app
from services.launcher import free_port
from tests.fixtures.bodies import b64, encoded, frame, json_body, msgpack_doc
from tests.fixtures.network import endpoint

MSGPACK = {"content-type": "application/msgpack"}


def _settings(**kw) -> GatewaySettings:
    return GatewaySettings(zenoh=ZenohSettings(listen=(endpoint(free_port()),)), **kw)


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(_settings(max_body_bytes=4 * 1024 * 1024)), raise_server_exceptions=False) as c:
        yield c


def _images(**over):
    imgs = json_body()["images"]
    imgs.update(over)
    return {k: v for k, v in imgs.items() if v is not None}


JSON_CASES = [
    ("missing view", json_body(images=_images(right_wrist=None)), "images.right_wrist", "missing"),
    ("extra view", json_body(images=_images(front=b64(frame(9)))), "images.front", "extra view"),
    ("oversized image", json_body(images=_images(top=b64(frame(1, (2049, 4, 3))))), "images.top", "2049x4"),
    ("undecodable JPEG", json_body(images=_images(top=b64(frame(1), "JPEG")[:300])), "images.top", "do not decode"),
    ("not base64", json_body(images=_images(top="???")), "images.top", "base64"),
    ("NaN state", None, "state[3]", "nan"),
    ("short state", json_body(state=[0.0] * 13), "state", "13 floats"),
    ("string state", json_body(state="zeros"), "state", "zeros"),
    ("unknown embodiment", json_body(embodiment="alohaa"), "embodiment", "alohaa"),
    ("empty instruction", json_body(instruction="   "), "instruction", "'   '"),
    ("over-long instruction", json_body(instruction="a" * 1001), "instruction", "1001 characters"),
    ("unknown field", json_body(speed=3), "speed", "unknown field"),
    ("bad robot id", json_body(robot_id="a/b"), "robot_id", "a/b"),
    ("bad return_future", json_body(return_future="yes"), "return_future", "yes"),
    ("missing instruction", {k: v for k, v in json_body().items() if k != "instruction"}, "instruction", "nothing"),
    ("not an object", [1, 2], "body", "list"),
]


@pytest.mark.parametrize("name, body, field, received", JSON_CASES, ids=[c[0] for c in JSON_CASES])
def test_json_bad_input_is_422_naming_the_field(client, name, body, field, received):
    if body is None:  # JSON has no NaN literal in the spec, but Python clients send it
        content = json.dumps(json_body(state=[0.0, 0.0, 0.0, float("nan")] + [0.0] * 10)).encode()
    else:
        content = json.dumps(body).encode()
    r = client.post("/act", content=content, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == field, err
    assert received.lower() in (err["received"] or "").lower(), err
    assert err["expected"] and field in err["message"]


MSGPACK_CASES = [
    ("float image", msgpack_doc(images={**msgpack_doc()["images"], "top": np.zeros((256, 384, 3), np.float32)}),
     "images.top", "float32"),
    ("wrong array size", msgpack_doc(images={**msgpack_doc()["images"], "top": np.zeros((256, 384), np.uint8)}),
     "images.top", "(256, 384)"),
    ("oversized jpeg bytes",
     msgpack_doc(images={**msgpack_doc()["images"], "top": encoded(frame(2, (8, 2100, 3)), "JPEG")}),
     "images.top", "8x2100"),
    ("oversized array", msgpack_doc(images={**msgpack_doc()["images"], "top": np.zeros((2049, 2, 3), np.uint8)}),
     "images.top", "(2049, 2, 3)"),
    ("garbage bytes", msgpack_doc(images={**msgpack_doc()["images"], "top": b"\x00" * 99}), "images.top", "99 bytes"),
    ("inf state", msgpack_doc(state=np.array([np.inf] + [0.0] * 13, np.float32)), "state[0]", "inf"),
    ("g1 state for aloha", msgpack_doc(state=np.zeros(16, np.float32)), "state", "16 floats"),
]


@pytest.mark.parametrize("name, doc, field, received", MSGPACK_CASES, ids=[c[0] for c in MSGPACK_CASES])
def test_msgpack_bad_input_is_422_naming_the_field(client, name, doc, field, received):
    r = client.post("/act", content=packb(doc), headers=MSGPACK)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == field and received in err["received"], err


def test_not_msgpack_is_422(client):
    r = client.post("/act", content=b"\xc1\xc1\xc1", headers=MSGPACK)
    assert r.status_code == 422 and r.json()["error"]["field"] == "body"
    r = client.post("/act", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "body"


@pytest.mark.parametrize("ctype", ["text/plain", "image/png", None])
def test_wrong_content_type_is_415(client, ctype):
    headers = {"content-type": ctype} if ctype else {}
    r = client.post("/act", content=b"hello", headers=headers)
    assert r.status_code == 415, r.text
    assert r.json()["error"]["field"] == "content-type"


def test_over_cap_is_413(client):
    r = client.post("/act", content=b"x" * (5 * 1024 * 1024), headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"]["field"] == "body"


def test_no_worker_is_503_naming_a_stage_at_once(client):
    r = client.post("/act", json=json_body())
    assert r.status_code == 503
    err = r.json()["error"]
    # "At once" without a clock: a gateway that queried the stage and waited out its timeout (10 s)
    # would answer "timeout"; "unavailable" with "no live worker" is the answer before any query.
    assert err["code"] == "unavailable" and "no live worker" in err["message"]
    assert err["stage"] in ("grounding", "encode") and err["stage"] in err["message"]


def test_readyz_names_missing_stages_and_misc_endpoints(client):
    r = client.get("/readyz")
    assert r.status_code == 503 and set(r.json()["missing"]) == {"grounding", "encode", "plan", "idm", "decode"}
    assert client.get("/healthz").json() == {"status": "ok", "instance": None}
    meta = client.get("/metadata").json()
    assert meta["protocol"] == "geact.v1" and meta["embodiments"]["aloha"]["dof"] == 14
    assert meta["action_key"] == "geact/v1/robots/{robot_id}/actions"
    metrics = client.get("/metrics").text
    assert "geact_requests_total" in metrics and 'geact_errors_total{code="invalid_argument"' in metrics
    assert client.get("/docs").status_code == 200
    assert "/act" in client.get("/openapi.json").json()["paths"]


def test_token_required_when_set():
    with TestClient(create_app(_settings(api_token="s3cret")), raise_server_exceptions=False) as c:
        r = c.post("/act", json=json_body())
        assert r.status_code == 401 and r.json()["error"]["field"] == "authorization"
        assert r.headers["www-authenticate"] == "Bearer"
        assert c.post("/act", json=json_body(), headers={"authorization": "Bearer nope"}).status_code == 401
        assert c.get("/metadata").status_code == 401 and c.get("/metrics").status_code == 401
        assert c.get("/healthz").status_code == 200  # liveness probes stay open
        # With the token, the request gets past auth (and fails later: no workers here).
        r = c.post("/act", json=json_body(), headers={"authorization": "Bearer s3cret"})
        assert r.status_code == 503
        assert c.get("/metadata", headers={"authorization": "Bearer s3cret"}).status_code == 200
