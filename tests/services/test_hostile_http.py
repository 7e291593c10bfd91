"""Generated hostile input for the HTTP API, in process (tests/fixtures/gateway.py): cases from the
app's own OpenAPI (schemathesis), and >= 1,000 broken JSON and msgpack /act bodies each. Every
reply is < 500, every 4xx carries the envelope naming the field, every 200 is a valid chunk.

Found here and fixed: a JSON "\\ud800" anywhere (a field name, a view name, the instruction) made
the error reply itself fail to encode (500), and an instruction with one passed every check and
broke packing the grounding request (500); a JSON `state` nested ~990 deep hit RecursionError
(500); routing's own 404/405 and FastAPI's parameter errors had no envelope; every unknown path
a scanner tried became a new /metrics label (unbounded memory).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import schemathesis
from hypothesis import given
from hypothesis import strategies as st
from schemathesis import GenerationMode

from geact_proto import MAX_INSTRUCTION_CHARS, ActionChunk, error_from_envelope, packb, unpackb

from services.gateway import create_app
from tests.fixtures.bodies import VIEWS
from tests.fixtures.gateway import error_of, settings, stub_gateway
from tests.fixtures.hostile import JSON_ONLY, VALID_MSGPACK, as_json, hostile_images, msgpack_bodies, valid_png
from tests.fixtures.strategies import (
    HOSTILE,
    SPECIAL_FLOATS,
    SPECIAL_INTS,
    TEXT,
    assert_names_field,
    field_head,
    mutated,
    outcome,
)

MSGPACK = "application/msgpack"
CAP = 4 * 1024 * 1024


@pytest.fixture(scope="module")
def client():
    with stub_gateway(max_body_bytes=CAP) as c:
        yield c


def check_reply(r, what: str = "/act") -> None:
    """The contract for any input: no 5xx; a 4xx names the field; a 200 is a chunk."""
    assert r.status_code < 500, (what, r.status_code, r.text[:500])
    if r.status_code >= 400:
        env = error_of(r)
        assert_names_field(error_from_envelope(env))
        outcome(f"{what} {r.status_code} {field_head(env.field)}")
        return
    outcome(f"{what} {r.status_code}")
    if what == "/act":
        doc = unpackb(r.content) if r.headers["content-type"].startswith(MSGPACK) else r.json()
        ActionChunk.from_wire(doc)


# --------------------------------------------------------------------------- from the OpenAPI

SCHEMA = schemathesis.openapi.from_dict(create_app(settings()).openapi())


def _send(client, case) -> None:
    kw = case.as_transport_kwargs(base_url="http://testserver")
    body = {k: kw[k] for k in ("json", "data", "content") if kw.get(k) is not None}
    if "data" in body and not isinstance(body["data"], (bytes, str)):
        body = {"data": body["data"]}  # a form (negative mode): httpx encodes it
    elif "data" in body:
        body = {"content": body["data"]}
    r = client.request(kw["method"], kw["url"], headers=kw.get("headers"), params=kw.get("params"), **body)
    op = case.operation.path
    if op == "/readyz" and r.status_code == 503:  # no workers here: not ready is the right answer
        assert r.json()["ready"] is False and r.json()["error"]["stage"]
        return
    check_reply(r, op)


ACT_CASES = st.one_of(SCHEMA["/act"]["POST"].as_strategy(generation_mode=GenerationMode.POSITIVE),
                      SCHEMA["/act"]["POST"].as_strategy(generation_mode=GenerationMode.NEGATIVE))


@pytest.mark.timeout(240)
@HOSTILE
@given(case=ACT_CASES)
def test_openapi_generated_act_requests(client, case):
    _send(client, case)


OTHER_OPERATIONS = [(p, m) for p, ms in SCHEMA.raw_schema["paths"].items() for m in ms
                    if p not in ("/act", "/console/events")]  # events: a stream that does not end


@pytest.mark.timeout(120)
@pytest.mark.parametrize("path, method", OTHER_OPERATIONS, ids=[p for p, _ in OTHER_OPERATIONS])
def test_openapi_generated_other_operations(client, path, method):
    op = SCHEMA[path][method.upper()]
    cases = st.one_of(op.as_strategy(generation_mode=GenerationMode.POSITIVE),
                      op.as_strategy(generation_mode=GenerationMode.NEGATIVE))

    @HOSTILE.__class__(HOSTILE, max_examples=50)
    @given(case=cases)
    def run(case):
        _send(client, case)

    run()


# --------------------------------------------------------------------------- our own bodies

def _json_values():
    scalars = st.one_of(st.none(), st.booleans(), SPECIAL_INTS, st.integers(), SPECIAL_FLOATS, TEXT,
                        st.sampled_from(JSON_ONLY), st.sampled_from([as_json(b) for b in hostile_images()]))
    return st.recursive(scalars, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                        st.dictionaries(st.one_of(TEXT, st.sampled_from(JSON_ONLY)),
                                                                        kids, max_size=4)), max_leaves=8)


VALID_JSON = {"embodiment": "aloha", "instruction": "pick up the red cube", "robot_id": "r1",
              "images": {v: as_json(valid_png()) for v in VIEWS}, "state": [0.0] * 14}


@pytest.mark.timeout(240)
@HOSTILE
@given(doc=mutated(VALID_JSON, pool=_json_values()), msgpack_reply=st.booleans())
def test_hostile_json_bodies(client, doc, msgpack_reply):
    # allow_nan: Python clients send NaN/Infinity literals; ensure_ascii keeps lone surrogates as \\ud800
    body = json.dumps(doc, allow_nan=True, ensure_ascii=True).encode()
    headers = {"content-type": "application/json", **({"accept": MSGPACK} if msgpack_reply else {})}
    check_reply(client.post("/act", content=body, headers=headers))


@pytest.mark.timeout(240)
@HOSTILE
@given(body=msgpack_bodies(), msgpack_reply=st.booleans())
def test_hostile_msgpack_bodies(client, body, msgpack_reply):
    headers = {"content-type": MSGPACK, **({"accept": MSGPACK} if msgpack_reply else {})}
    check_reply(client.post("/act", content=body, headers=headers))


# --------------------------------------------------------------------------- named cases

def _post_json(client, **over):
    return client.post("/act", content=json.dumps(dict(VALID_JSON, **over), ensure_ascii=True).encode(),
                       headers={"content-type": "application/json"})


def _err(r, status=422):
    assert r.status_code == status, r.text
    env = error_of(r)
    assert_names_field(error_from_envelope(env))
    return env


@pytest.mark.parametrize("where", ["instruction", "field name", "view name"])
def test_lone_surrogates_are_422_naming_the_field(client, where):
    if where == "instruction":
        env = _err(_post_json(client, instruction="pick \ud800 up"))
        assert env.field == "instruction" and "surrogate" in env.received
    elif where == "field name":
        env = _err(client.post("/act", content=json.dumps({**VALID_JSON, "\ud800": 1}).encode(),
                               headers={"content-type": "application/json"}))
        assert env.field == "\\ud800"
    else:
        env = _err(_post_json(client, images={**VALID_JSON["images"], "\udcff": as_json(valid_png())}))
        assert env.field == "images.\\udcff"


@pytest.mark.parametrize("text", ["a" * MAX_INSTRUCTION_CHARS, "\U0001F600" * MAX_INSTRUCTION_CHARS,
                                  "e\u0301" * (MAX_INSTRUCTION_CHARS // 2), "\u4e2d" * MAX_INSTRUCTION_CHARS])
def test_unicode_instruction_at_the_limit_is_served_and_one_more_is_422(client, text):
    assert _post_json(client, instruction=text).status_code == 200  # the stub has no token window
    env = _err(_post_json(client, instruction=text + "x"))
    assert env.field == "instruction" and f"{MAX_INSTRUCTION_CHARS + 1} characters" in env.received


def test_deep_json_nesting_is_422(client):
    for depth in (33, 500, 985, 990, 995, 5000):
        body = json.dumps(dict(VALID_JSON, state=[0.0])).replace("[0.0]", "[" * depth + "0.0" + "]" * depth)
        r = client.post("/act", content=body.encode(), headers={"content-type": "application/json"})
        env = _err(r)
        assert env.field.startswith("state") or env.field == "body", env


@pytest.mark.parametrize("state", [[math.nan] * 14, [math.inf] + [0.0] * 13, [0.0] * 13 + [-math.inf], [1e39] * 14])
def test_non_finite_state_is_422_naming_the_element(client, state):
    env = _err(client.post("/act", content=json.dumps(dict(VALID_JSON, state=state), allow_nan=True).encode(),
                           headers={"content-type": "application/json"}))
    assert env.field.startswith("state[")
    with np.errstate(over="ignore"):  # 1e39 becomes inf in float32, as a robot's cast would
        arr = np.array(state, np.float64).astype(np.float32)
    env = _err(client.post("/act", content=packb(dict(VALID_MSGPACK, state=arr)), headers={"content-type": MSGPACK}))
    assert env.field.startswith("state[")


@pytest.mark.parametrize("raw", hostile_images(), ids=range(len(hostile_images())))
def test_hostile_images_name_the_view(client, raw):
    r = client.post("/act", content=packb(dict(VALID_MSGPACK, images={**VALID_MSGPACK["images"], "top": raw})),
                    headers={"content-type": MSGPACK})
    if r.status_code == 200:  # grayscale/RGBA of the right size are converted, as documented
        return
    assert _err(r).field == "images.top"


@pytest.mark.parametrize("shape, dtype", [((0, 384, 3), "uint8"), ((0, 0, 0), "uint8"), ((2048, 3072, 3), "uint8"),
                                          ((256, 384, 3), "float32"), ((256, 384, 3, 0), "uint8")])
def test_zero_sized_and_huge_arrays_name_the_view(client, shape, dtype):
    images = {**VALID_MSGPACK["images"], "left_wrist": np.zeros(shape, dtype)}
    r = client.post("/act", content=packb(dict(VALID_MSGPACK, images=images)), headers={"content-type": MSGPACK})
    if r.status_code == 413:  # 2048x3072x3 is over this app's 4 MiB cap
        assert _err(r, 413).field == "body"
        return
    assert _err(r).field == "images.left_wrist"


@pytest.mark.parametrize("view", ["front", "", "TOP", "top ", "images", "cam_high"])
def test_wrong_view_names_are_named(client, view):
    images = dict(VALID_MSGPACK["images"])
    images[view] = images.pop("top")
    body = packb(dict(VALID_MSGPACK, images=images))
    env = _err(client.post("/act", content=body, headers={"content-type": MSGPACK}))
    assert env.field in (f"images.{view}", "images.top")


def test_routing_errors_carry_the_envelope_and_do_not_grow_metrics(client):
    for i in range(20):
        env = _err(client.get(f"/scan/{i}/admin.php"), 404)
        assert env.code.value == "not_found" and env.field == "path"
    env = _err(client.get("/act"), 405)
    assert env.field == "method" and "POST" in env.expected
    env = _err(client.get("/console/frames/r1/notanint/view/top/0.jpg"), 422)
    assert env.field == "seq"
    env = _err(client.get("/console/static/../../etc/passwd"), 404)
    _err(client.post("/act", content=b"{", headers={"content-type": "application/json"}))
    metrics = client.get("/metrics").text
    assert "/scan/" not in metrics and 'endpoint="unmatched"' in metrics
    assert 'geact_requests_total{endpoint="/act",status="422"}' in metrics  # matched routes keep their name
    assert 'endpoint="/console/frames/{robot_id}/{seq}/{kind}/{view}/{index}.jpg"' in metrics
