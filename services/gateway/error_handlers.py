"""Every failure of an HTTP request -> the error envelope (errors.py) with its status, in JSON or in
msgpack as the client asked, counted in the app's metrics. Exception handlers take no dependencies
in FastAPI, so `install` hands them the app's `Metrics` once, when the app is built.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from geact_proto import ErrorCode, MethodNotAllowed, NotFound, ProtocolError, ValidationFailure, WireError
from geact_proto.schemas._arrays import describe

from services.gateway.errors import error_body, status_of
from services.gateway.metrics import Metrics
from services.gateway.request import MSGPACK, wants_msgpack

log = logging.getLogger("geact.gateway")


def endpoint(request: Request) -> str:
    # The route's template, never the raw path: a label per path a scanner tries would grow
    # /metrics (and the gateway's memory) without bound.
    route = request.scope.get("route")
    return getattr(route, "path", None) or "unmatched"


def error_response(request: Request, err: BaseException, status: int) -> Response:
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    if status == 408:
        # The rest of a half-sent body may still be on the way: end the connection with the reply.
        headers = {"Connection": "close"}
    if wants_msgpack(request.headers.get("accept")):
        return Response(WireError.from_exception(err).packb(), status_code=status, media_type=MSGPACK,
                        headers=headers)
    return JSONResponse(error_body(err), status_code=status, headers=headers)


def install(app: FastAPI, metrics: Metrics) -> None:
    @app.exception_handler(ProtocolError)
    async def protocol_error(request: Request, exc: ProtocolError) -> Response:
        status = status_of(exc)
        if exc.envelope.stage in (None, "gateway"):  # stage errors were counted where the hop failed
            metrics.errors.labels(exc.envelope.code.value, "gateway").inc()
        metrics.requests.labels(endpoint(request), str(status)).inc()
        return error_response(request, exc, status)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        # Routing's own 404/405 (and any HTTPException) get the envelope too, naming what is wrong.
        path, method = request.url.path, request.method
        if exc.status_code == 404:
            err: ProtocolError = NotFound(f"path: no route for {path!r} ({exc.detail})", field="path",
                                          expected="a path of the API (GET /openapi.json lists them)", received=path)
        elif exc.status_code == 405:
            allowed = (exc.headers or {}).get("allow", (exc.headers or {}).get("Allow", ""))
            err = MethodNotAllowed(f"method: {method} is not served on {path!r}", field="method",
                                   expected=allowed or "another method", received=method)
        else:
            err = ProtocolError(f"{exc.status_code}: {exc.detail}", field="request", expected="a valid request",
                                received=f"{method} {path}",
                                code=ErrorCode.INVALID_ARGUMENT if exc.status_code < 500 else ErrorCode.INTERNAL)
            metrics.requests.labels(endpoint(request), str(exc.status_code)).inc()
            return error_response(request, err, exc.status_code)
        return await protocol_error(request, err)

    @app.exception_handler(RequestValidationError)
    async def bad_parameter(request: Request, exc: RequestValidationError) -> Response:
        # FastAPI's own parameter checks (e.g. an int path segment): same envelope as ours.
        first = (exc.errors() or [{}])[0]
        loc = [str(x) for x in first.get("loc", ())]
        field = ".".join(loc[1:]) if len(loc) > 1 else (loc[0] if loc else "request")
        return await protocol_error(request, ValidationFailure(field, str(first.get("msg", "a valid value")),
                                                               describe(first.get("input"))))

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> Response:
        # Last resort only: every known failure is a ProtocolError with its own status.
        log.exception("unexpected error on %s", request.url.path)
        metrics.errors.labels("internal", "gateway").inc()
        metrics.requests.labels(endpoint(request), "500").inc()
        return error_response(request, exc, 500)
