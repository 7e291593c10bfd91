"""A gateway whose stage hops are answered in process: the real app, body parsing, Observation
checks, orchestrator (it still builds, packs and decodes every stage request and result), reply
encoding and Zenoh observation subscriber; only the worker round trip is replaced by a canned,
shape-correct result. Generated tests send thousands of requests through it in seconds, and any
request that passes the gateway's checks gets a 200, so "no 5xx" means exactly that.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Any, Iterator

import numpy as np
from fastapi.testclient import TestClient

from geact_proto import DecodeResult, EncodeResult, GroundingResult, IdmResult, PlanResult, Stage, WireError, unpackb

from services.gateway import GatewaySettings, create_app
from services.launcher import free_port
from services.zconfig import ZenohSettings
from tests.services.helpers import endpoint

TOKENS, CHANNELS = 4, 2


def _result(stage: Stage, req: Any):
    if stage is Stage.GROUNDING:
        return GroundingResult(states=np.zeros((2, 4, 8), np.float32), mask=np.ones(4, bool))
    if stage is Stage.ENCODE:
        return EncodeResult(latents=np.zeros((req.images.shape[0], 1, TOKENS, CHANNELS), np.float32))
    if stage is Stage.PLAN:
        return PlanResult(future=np.zeros((req.latents.shape[0], 6, TOKENS, CHANNELS), np.float32))
    if stage is Stage.IDM:
        dof = req.state.shape[0]
        return IdmResult(actions=np.tile(req.state, (52, 1)), sparse_actions=np.zeros((2, dof), np.float32))
    if stage is Stage.DECODE:
        return DecodeResult(frames=np.zeros((*req.latents.shape[:2], 8, 8, 3), np.uint8))
    raise AssertionError(stage)


async def stub_call(stage: Stage, req: Any, result_type: type, timing: dict[str, float]) -> Any:
    """Orchestrator.call without Zenoh: the request is packed and decoded as a worker would."""
    received = type(req).unpackb(req.packb())
    timing[stage.value], timing[f"{stage.value}.queue"], timing[f"{stage.value}.hop"] = 0.1, 0.0, 0.0
    return result_type.unpackb(_result(stage, received).packb())


def settings(**kw) -> GatewaySettings:
    return GatewaySettings(zenoh=ZenohSettings(listen=(endpoint(free_port()),)), **kw)


def stub_hops(app) -> None:
    gw = app.state.gateway
    gw.orchestrator.call = stub_call
    gw.orchestrator.model = "stub"  # no health query to workers that do not exist


@contextmanager
def stub_gateway(**kw) -> Iterator[TestClient]:
    """A TestClient on a gateway with stubbed hops (and its Zenoh listener on a free port)."""
    s = settings(**kw)
    with TestClient(create_app(s), raise_server_exceptions=False) as client:
        stub_hops(client.app)
        client.zenoh_endpoint = s.zenoh.listen[0]
        yield client


def error_of(reply) -> Any:
    """The envelope of an error reply, JSON or msgpack."""
    if reply.headers.get("content-type", "").startswith("application/msgpack"):
        return WireError.from_wire(unpackb(reply.content)).error
    return WireError.from_wire(reply.json()).error
