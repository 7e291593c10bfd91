"""POST /act's 200 in /openapi.json (services/gateway/openapi_chunk.py) describes the chunk the
gateway really sends: a served JSON reply validates against the published schema (jsonschema_rs,
which schemathesis brings), the schema is not vacuous (a chunk missing a field or a row fails), and
the msgpack variant carries the same fields with float32 arrays."""

from __future__ import annotations

import numpy as np
import pytest

from geact_proto import unpackb

from tests.fixtures.bodies import json_body
from tests.fixtures.gateway import stub_gateway

jsonschema_rs = pytest.importorskip("jsonschema_rs", reason="comes with schemathesis (the test extra)")


@pytest.fixture(scope="module")
def served():
    with stub_gateway() as client:
        reply = client.post("/act", json=json_body(robot_id="arm-1"))
        packed = client.post("/act", json=json_body(), headers={"accept": "application/msgpack"})
        ok = client.app.openapi()["paths"]["/act"]["post"]["responses"]["200"]
    assert reply.status_code == 200 and packed.status_code == 200, (reply.text, packed.text)
    return ok, reply.json(), packed


def test_a_served_json_chunk_validates(served):
    ok, chunk, _ = served
    schema = ok["content"]["application/json"]["schema"]
    jsonschema_rs.validator_for(schema).validate(chunk)
    assert set(schema["required"]) <= set(chunk)
    described = {k: v["description"] for k, v in schema["properties"].items()}
    assert "absolute joint targets" in described["actions"] and "radians" in described["actions"]
    assert "seconds" in described["dt"]


@pytest.mark.parametrize("break_it", [
    lambda c: c.pop("execute_n"),
    lambda c: c["actions"].pop(),                       # 51 rows
    lambda c: c["sparse_actions"][0].append("x"),
    lambda c: c.update(protocol="geact.v2"),
    lambda c: c.update(timing_ms={"idm": 1.0}),          # no total
], ids=["no execute_n", "51 rows", "a string action", "another protocol", "no total"])
def test_the_schema_refuses_a_broken_chunk(served, break_it):
    ok, chunk, _ = served
    broken = {k: (list(map(list, v)) if k in ("actions", "sparse_actions") else v) for k, v in chunk.items()}
    broken["timing_ms"] = dict(chunk["timing_ms"])
    break_it(broken)
    assert not jsonschema_rs.validator_for(ok["content"]["application/json"]["schema"]).is_valid(broken)


def test_the_msgpack_variant_is_described_and_carries_the_same_fields(served):
    ok, chunk, packed = served
    assert packed.headers["content-type"].startswith("application/msgpack")
    assert "ext type 1" in ok["content"]["application/msgpack"]["schema"]["description"]
    doc = unpackb(packed.content)
    assert set(doc) == set(chunk) | {"future_frames"} and doc["future_frames"] is None
    for key, rows in (("actions", 52), ("sparse_actions", 2)):
        assert isinstance(doc[key], np.ndarray) and doc[key].dtype == np.float32 and doc[key].shape == (rows, 14)
    as_json = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in doc.items()}
    jsonschema_rs.validator_for(ok["content"]["application/json"]["schema"]).validate(as_json)
