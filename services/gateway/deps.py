"""What a route may ask for, as `Annotated[T, Depends(getter)]` aliases (FastAPI's documented shape).

The lifespan (app.py) builds one `Gateway` and keeps it on `app.state.gateway`; `get_gateway` is the
only place that looks it up, and every other getter derives from it, so a handler names what it
needs (`gw: GatewayDep`, `metrics: MetricsDep`...) and one app's state never leaks into another's
(tests build several apps in one process).
"""

from __future__ import annotations

import hmac
from concurrent.futures import Executor
from typing import Annotated

from fastapi import Depends, Request

from geact_proto import Unauthenticated

from services.gateway.futures import FutureStore
from services.gateway.gateway import Gateway
from services.gateway.metrics import Metrics
from services.gateway.replicas import ReplicaTracker
from services.gateway.settings import GatewaySettings


def get_gateway(request: Request) -> Gateway:
    return request.app.state.gateway


GatewayDep = Annotated[Gateway, Depends(get_gateway)]


def get_settings(gw: GatewayDep) -> GatewaySettings:
    return gw.settings


def get_metrics(gw: GatewayDep) -> Metrics:
    return gw.metrics


def get_futures(gw: GatewayDep) -> FutureStore:
    return gw.futures


def get_replicas(gw: GatewayDep) -> ReplicaTracker:
    return gw.replicas


def get_executor(gw: GatewayDep) -> Executor:
    """The pool for blocking and CPU work (Zenoh gets, image decoding and encoding): never the event loop."""
    return gw.executor


SettingsDep = Annotated[GatewaySettings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
FuturesDep = Annotated[FutureStore, Depends(get_futures)]
ReplicasDep = Annotated[ReplicaTracker, Depends(get_replicas)]
ExecutorDep = Annotated[Executor, Depends(get_executor)]


def authorized(request: Request, settings: SettingsDep) -> None:
    """`dependencies=[Depends(authorized)]`: 401 unless `Authorization: Bearer <GEACT_API_TOKEN>`
    (open when no token is set). The header is read from the request rather than declared as a
    Header parameter, so it is not listed as a parameter of every operation in the OpenAPI document."""
    token = settings.api_token
    if token is None:
        return
    got = request.headers.get("authorization", "")
    if not (got.startswith("Bearer ") and hmac.compare_digest(got[7:].strip().encode(), token.encode())):
        raise Unauthenticated("authorization: expected 'Bearer <GEACT_API_TOKEN>'", field="authorization",
                              expected="Bearer <token>", received="a wrong token" if got else "nothing")
