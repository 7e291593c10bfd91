"""The gateway's HTTP API, one `APIRouter` that app.py:create_app includes (the console's pages are
the console package's own router). Handlers take what they need through the deps.py aliases and
hold no state of their own; failures are raised as ProtocolErrors and answered by error_handlers.py.
"""

from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from geact_proto import StageUnavailable, ValidationFailure
from geact_proto.schemas._arrays import describe

from services.gateway.body import read_body
from services.gateway.deps import (
    ExecutorDep,
    FuturesDep,
    GatewayDep,
    MetricsDep,
    ReplicasDep,
    SettingsDep,
    authorized,
)
from services.gateway.errors import error_body
from services.gateway.images import encode_png, png_base64
from services.gateway.openapi import ACT_OPENAPI, ACT_SUMMARY
from services.gateway.request import MSGPACK, parse_body, wants_msgpack

router = APIRouter()


@router.post("/act", dependencies=[Depends(authorized)], openapi_extra=ACT_OPENAPI, summary=ACT_SUMMARY)
async def act(request: Request, gw: GatewayDep, settings: SettingsDep, metrics: MetricsDep) -> Response:
    t0 = time.perf_counter()
    body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s)
    loop = asyncio.get_running_loop()
    # Image decoding is CPU work: off the event loop so other robots' requests keep moving.
    req = await loop.run_in_executor(gw.executor, lambda: parse_body(
        body, request.headers.get("content-type"), max_bytes=settings.max_body_bytes))
    parse_ms = (time.perf_counter() - t0) * 1e3
    chunk = await gw.act(req, publish=True, parse_ms=parse_ms)
    timing = dict(chunk.timing_ms, parse=parse_ms, total=(time.perf_counter() - t0) * 1e3)
    chunk = chunk.model_copy(update={"timing_ms": timing})
    metrics.requests.labels("/act", "200").inc()
    if wants_msgpack(request.headers.get("accept")):
        return Response(chunk.packb(), media_type=MSGPACK)
    return JSONResponse(chunk.to_json_dict())


@router.get("/futures/{chunk_id}", dependencies=[Depends(authorized)],
            summary="The predicted frames of a chunk asked with return_future (geact_proto.PredictedFrames)",
            responses={404: {"description": "not a chunk of the last ones asked with return_future"},
                       503: {"description": "the decode failed, or is still running after wait_s "
                                            "(the envelope names stage 'decode')"}})
async def futures(request: Request, chunk_id: str, store: FuturesDep, executor: ExecutorDep, metrics: MetricsDep,
                  wait_s: float = 5.0) -> Response:
    if not 0 <= wait_s <= 30:
        raise ValidationFailure("wait_s", "seconds in [0, 30]", describe(wait_s))
    result = await store.get(chunk_id, wait_s)
    msgpack_out = wants_msgpack(request.headers.get("accept"))
    enc = encode_png if msgpack_out else png_base64  # PNG bytes in msgpack, base64 PNG in JSON
    frames = await asyncio.get_running_loop().run_in_executor(
        executor, lambda: {v: [enc(f) for f in fs] for v, fs in result.frames.items()})
    out = result.model_copy(update={"frames": frames})
    metrics.requests.labels("/futures/{chunk_id}", "200").inc()
    if msgpack_out:
        return Response(out.packb(), media_type=MSGPACK)
    return JSONResponse(out.to_json_dict())


@router.get("/healthz", summary="The gateway process is up (no dependency checks)")
async def healthz(settings: SettingsDep) -> dict:
    return {"status": "ok", "instance": settings.instance_id}


def _count_workers(replicas: ReplicasDep, metrics: MetricsDep) -> dict[str, list[str]]:
    # The gauge is set when it is read (here and /metrics), not on every liveliness change.
    snap = replicas.snapshot()
    for stage, ids in snap.items():
        metrics.live_workers.labels(stage).set(len(ids))
    return snap


@router.get("/readyz", summary="200 only when every stage has a live worker and a request has gone through them")
async def readyz(gw: GatewayDep, replicas: ReplicasDep, metrics: MetricsDep, settings: SettingsDep) -> Response:
    snap = _count_workers(replicas, metrics)
    missing = replicas.missing()
    if missing:
        err = StageUnavailable(f"no live worker for stage(s) {missing}", stage=missing[0])
        body = dict(error_body(err), ready=False, missing=missing, workers=snap, instance=settings.instance_id)
        return JSONResponse(body, status_code=503)
    if not gw.warm_state():  # the first request through these workers runs now, not in a robot's call
        err = StageUnavailable("warming up: a request of the gateway's own is going through every stage")
        body = dict(error_body(err), ready=False, missing=[], warming=True, workers=snap,
                    instance=settings.instance_id)
        return JSONResponse(body, status_code=503)
    return JSONResponse({"ready": True, "missing": [], "workers": snap, "instance": settings.instance_id})


@router.get("/metadata", dependencies=[Depends(authorized)], summary="geact_proto.Metadata")
async def metadata(gw: GatewayDep) -> dict:
    return (await gw.metadata()).to_wire()


@router.get("/metrics", dependencies=[Depends(authorized)], summary="Prometheus metrics")
async def prometheus(replicas: ReplicasDep, metrics: MetricsDep) -> Response:
    _count_workers(replicas, metrics)
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
