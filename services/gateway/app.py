"""FastAPI gateway, built by `create_app(settings)`; everything (Zenoh session, liveliness
tracking, the observation subscriber, the thread pool) is created in `lifespan` and closed
there, so importing this module does nothing and tests can build several apps.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING, Any, Optional

import msgpack
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from geact_proto import (
    ACTION_KEY_TEMPLATE,
    EMBODIMENT_REGISTRY,
    EMBODIMENTS,
    MAX_ACTION_DIM,
    MAX_INSTRUCTION_CHARS,
    OBSERVATION_KEY_TEMPLATE,
    ActionChunk,
    ErrorCode,
    Metadata,
    MethodNotAllowed,
    NotFound,
    PayloadTooLarge,
    PredictedFrames,
    ProtocolError,
    RequestTimeout,
    StageUnavailable,
    Unauthenticated,
    ValidationFailure,
    WireError,
    action_key,
    futures_key,
)
from geact_proto.schemas._arrays import describe
from geact_proto.zconfig import open_session

from services.gateway.admission import Admission
from services.gateway.console import ConsoleStore, add_console_routes
from services.gateway.errors import error_body, status_of
from services.gateway.futures import FutureStore
from services.gateway.images import encode_png, png_base64
from services.gateway.metrics import Metrics
from services.gateway.observations import ObservationServer
from services.gateway.orchestrator import Orchestrator
from services.gateway.replicas import ReplicaTracker
from services.gateway.request import ActRequest, parse_body, wants_msgpack
from services.gateway.settings import GatewaySettings
from services.zrpc import HEALTH_SELECTOR

if TYPE_CHECKING:
    from services.gateway.openpi import OpenpiSettings

log = logging.getLogger("geact.gateway")
MSGPACK = "application/msgpack"

ACT_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {
                "type": "object", "required": ["embodiment", "instruction", "images", "state"],
                "additionalProperties": False,
                "properties": {
                    "embodiment": {"type": "string", "enum": list(EMBODIMENTS), "example": "aloha"},
                    "instruction": {"type": "string", "minLength": 1, "maxLength": MAX_INSTRUCTION_CHARS},
                    "images": {"type": "object", "description": "view name -> base64 JPEG or PNG, 256x384 (the "
                                                                "embodiment's views, GET /metadata)",
                               "propertyNames": {"enum": sorted({v for e in EMBODIMENT_REGISTRY.values()
                                                                 for v in e.views})},
                               "additionalProperties": {"type": "string", "format": "byte"}},
                    "state": {"type": "array", "items": {"type": "number"}, "minItems": 1,
                              "maxItems": MAX_ACTION_DIM, "description": "proprio, dof finite floats"},
                    "robot_id": {"type": "string", "default": "default", "pattern": "^[A-Za-z0-9_-]{1,64}$"},
                    "return_future": {"type": "boolean", "default": False}}}},
            MSGPACK: {"schema": {"type": "string", "format": "binary",
                                 "description": "the same fields; images as JPEG/PNG bytes or uint8 [256,384,3] "
                                                "arrays in the geact tensor codec"}},
        },
    },
    "responses": {"200": {"description": "geact_proto.ActionChunk (JSON, or msgpack with Accept: "
                                         "application/msgpack)"},
                  "401": {"description": "missing/wrong bearer token"},
                  "408": {"description": "the body did not arrive within the body timeout (slow client)"},
                  "413": {"description": "body over the cap"},
                  "415": {"description": "content type is neither JSON nor msgpack"},
                  "422": {"description": "a field is wrong; the envelope names it"},
                  "503": {"description": "a stage has no live worker or timed out; the envelope names it"}},
}


class Gateway:
    """The live state the routes use; built in lifespan."""

    def __init__(self, settings: GatewaySettings, session: Any, metrics: Metrics):
        self.settings = settings
        self.session = session
        self.metrics = metrics
        self.executor = ThreadPoolExecutor(settings.zenoh_threads, thread_name_prefix="zget")
        self.replicas = ReplicaTracker().start(session)
        self.orchestrator = Orchestrator(session, self.replicas, settings.timeouts, metrics, self.executor)
        self.observations: Optional[ObservationServer] = None
        self.admission = Admission()  # requests in flight; the drain on SIGTERM (serve_http)
        # The console keeps the latest request per robot (references, no copies) and encodes its
        # thumbnails in a thread of its own, so a busy browser never competes with stage hops.
        self.console = (ConsoleStore(settings.console_robots, settings.console_window_s)
                        if settings.console_robots > 0 else None)
        self.console_pool = ThreadPoolExecutor(1, thread_name_prefix="console")
        self.futures = FutureStore(settings.futures_kept)  # predicted frames by chunk_id (GET /futures)

    def close(self) -> None:
        if self.observations is not None:
            self.observations.stop()
        self.replicas.stop()
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.console_pool.shutdown(wait=False, cancel_futures=True)

    async def model_name(self) -> str:
        """The model the workers run (from a health reply), else the configured name."""
        if self.orchestrator.model is None:
            def ask() -> Optional[str]:
                for reply in self.session.get(HEALTH_SELECTOR, timeout=0.5):
                    if reply.ok is not None:
                        try:
                            return str(msgpack.unpackb(reply.ok.payload.to_bytes())["model"])
                        except Exception:
                            continue
                return None
            self.orchestrator.model = await asyncio.get_running_loop().run_in_executor(self.executor, ask)
        return self.orchestrator.model or self.settings.model_name or "unknown"

    async def act(self, req: ActRequest, *, publish: bool, parse_ms: Optional[float] = None) -> ActionChunk:
        """`parse_ms`: what decoding the body cost the caller (HTTP, openpi), for the console.
        With return_future the chunk comes back at once and its predicted frames follow
        (`_follow`: GET /futures/{chunk_id} and the robot's futures key)."""
        t0 = time.perf_counter()
        with self.admission.admit():  # 503 at once while the gateway shuts down
            await self.model_name()
            chunk, decode = await self.admission.guard(self.orchestrator.act(req.observation, req.return_future))
        if decode is not None:
            self._follow(chunk, decode, t0)
        if publish and self.settings.publish_actions:
            # The topic carries the chunk only: predicted frames have their own key (~100x its size).
            self.session.put(action_key(req.observation.robot_id), chunk.packb())
        elapsed = time.perf_counter() - t0
        self.metrics.request_seconds.labels("act").observe(elapsed)
        if self.console is not None:
            timing = dict(chunk.timing_ms, total=elapsed * 1e3 + (parse_ms or 0.0))
            if parse_ms is not None:
                timing["parse"] = parse_ms
            try:
                self.console.record(req.observation, chunk, None, timing)  # references only: O(1)
            except Exception:  # the console must never fail a request
                log.exception("console: could not record the request")
        return chunk

    def _follow(self, chunk: ActionChunk, decode: "asyncio.Future", t0: float) -> None:
        """When the decode started beside the IDM finishes: keep its frames for GET /futures, show
        them in the console, publish them on the robot's futures key. Runs on the event loop."""
        chunk_id, robot_id = chunk.chunk_id, chunk.robot_id
        self.futures.expect(chunk_id)

        def done(task: "asyncio.Future") -> None:
            if task.cancelled():
                return
            err = task.exception()
            if err is not None:
                self.futures.fail(chunk_id, err)
                return
            frames, hop = task.result()
            result = PredictedFrames(chunk_id=chunk_id, frames=frames, robot_id=robot_id,
                                     timing_ms={"decode": hop.get("decode", 0.0),
                                                "total": (time.perf_counter() - t0) * 1e3})
            self.futures.resolve(chunk_id, result)
            self.metrics.request_seconds.labels("futures").observe(result.timing_ms["total"] / 1e3)
            if self.console is not None:
                self.console.attach_future(robot_id or "default", chunk_id, frames)
            if self.settings.publish_actions and robot_id is not None:
                # ~5 MB of raw frames: packed off the event loop
                self.executor.submit(self._publish_futures, robot_id, result)

        decode.add_done_callback(done)

    def _publish_futures(self, robot_id: str, frames: PredictedFrames) -> None:
        try:
            self.session.put(futures_key(robot_id), frames.packb())
        except Exception:  # a closing session, an oversized payload: the HTTP path still has them
            log.warning("could not publish the predicted frames of %s", frames.chunk_id, exc_info=True)


def serve_http(app: FastAPI, drain_s: float = 2.0, **uvicorn_kwargs: Any) -> None:
    """uvicorn.run, with a drain first on SIGTERM/SIGINT (services/gateway/admission.py): new
    requests get 503 at once and every response closes its connection; the server stops as soon as
    nothing is in flight, or `drain_s` later after answering what is left with 503. The console's
    event streams end at once (uvicorn waits for open responses, and an event stream never ends).
    A second signal stops at once."""
    import uvicorn

    class Server(uvicorn.Server):
        drain_until: Optional[float] = None
        abandon_until: Optional[float] = None
        drain_signal: int = signal.SIGTERM

        def handle_exit(self, sig, frame) -> None:
            gw = getattr(app.state, "gateway", None)
            if gw is not None and gw.console is not None:
                gw.console.close()
            if gw is None or self.drain_until is not None:  # not started yet, or the second signal
                super().handle_exit(sig, frame)
                return
            gw.admission.drain()
            self.drain_signal, self.drain_until = sig, time.monotonic() + drain_s
            log.info("%s: draining (%d request(s) in flight, at most %.1f s)", signal.Signals(sig).name,
                     gw.admission.inflight, drain_s)
            # From now on every response closes its connection (uvicorn's lame-duck mode), so no
            # keep-alive connection is left for a client to send a request into as the socket closes.
            state = getattr(self, "server_state", None)
            if state is not None and hasattr(state, "lame_duck"):
                state.lame_duck = True
                for conn in list(state.connections):
                    if hasattr(conn, "retire"):
                        conn.retire(within=0.0)

        async def on_tick(self, counter: int) -> bool:
            if self.drain_until is not None and not self.should_exit:
                adm, now = app.state.gateway.admission, time.monotonic()
                if adm.inflight == 0 or (self.abandon_until is not None and now >= self.abandon_until):
                    log.info("drained: stopping (%d request(s) still in flight)", adm.inflight)
                    super().handle_exit(self.drain_signal, None)
                elif now >= self.drain_until and self.abandon_until is None:
                    log.warning("drain: %d request(s) still in flight after %.1f s: answering them with 503",
                                adm.inflight, drain_s)
                    adm.abandon()
                    self.abandon_until = now + 0.5
            return await super().on_tick(counter)

    Server(uvicorn.Config(app, **uvicorn_kwargs)).run()


def create_app(settings: GatewaySettings, openpi: Optional["OpenpiSettings"] = None) -> FastAPI:
    """`openpi`: also serve the openpi websocket protocol on its own port (services/gateway/openpi.py)."""
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        with open_session(settings.zenoh) as session:
            gw = Gateway(settings, session, metrics)
            if settings.serve_observations:
                async def handle(req: ActRequest) -> bytes:
                    chunk = await gw.act(req, publish=False)
                    metrics.requests.labels("zenoh_observation", "ok").inc()
                    return chunk.packb()

                def on_error(e: BaseException) -> None:
                    code = e.envelope.code.value if isinstance(e, ProtocolError) else "internal"
                    metrics.requests.labels("zenoh_observation", code).inc()

                gw.observations = ObservationServer(session, asyncio.get_running_loop(),
                                                    settings.max_observation_bytes, handle, on_error,
                                                    executor=gw.executor, admission=gw.admission).start()
            app.state.gateway = gw
            app.state.openpi = None
            try:
                if openpi is not None:
                    from services.gateway.openpi import OpenpiServer

                    app.state.openpi = await OpenpiServer(gw, openpi).start()
                yield
            finally:
                if app.state.openpi is not None:
                    await app.state.openpi.stop()
                gw.close()

    app = FastAPI(title="GE-Act 2.0 gateway", version="1", lifespan=lifespan,
                  description="POST /act: observation -> action chunk over the Zenoh worker pipeline.")

    def gateway(request: Request) -> Gateway:
        return request.app.state.gateway

    def authorized(request: Request) -> None:
        token = settings.api_token
        if token is None:
            return
        got = request.headers.get("authorization", "")
        if not (got.startswith("Bearer ") and hmac.compare_digest(got[7:].strip().encode(), token.encode())):
            raise Unauthenticated("authorization: expected 'Bearer <GEACT_API_TOKEN>'", field="authorization",
                                  expected="Bearer <token>", received="a wrong token" if got else "nothing")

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

    async def read_body(request: Request) -> bytes:
        cap, limit = settings.max_body_bytes, settings.body_timeout_s
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > cap:
            raise PayloadTooLarge("body", f"at most {cap} bytes", f"{declared} bytes (content-length)")
        chunks: list[bytes] = []
        size = 0

        async def collect() -> None:
            nonlocal size
            async for part in request.stream():
                size += len(part)
                if size > cap:
                    raise PayloadTooLarge("body", f"at most {cap} bytes", f"more than {cap} bytes")
                chunks.append(part)

        try:
            # uvicorn has no body timeout of its own: without this a client that trickles its body
            # holds the request (and what it buffered) for as long as it keeps the socket open.
            await asyncio.wait_for(collect(), limit)
        except asyncio.TimeoutError:
            raise RequestTimeout(f"body: expected the whole body within {limit:g} s (--body-timeout), received "
                                 f"{size} bytes of {declared or 'an unknown number of'} by then",
                                 field="body", expected=f"the whole body within {limit:g} s",
                                 received=f"{size} bytes in {limit:g} s") from None
        return b"".join(chunks)

    @app.post("/act", dependencies=[Depends(authorized)], openapi_extra=ACT_OPENAPI,
              summary="Observation -> action chunk (52 dense + 2 sparse actions)")
    async def act(request: Request) -> Response:
        gw = gateway(request)
        t0 = time.perf_counter()
        body = await read_body(request)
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

    @app.get("/futures/{chunk_id}", dependencies=[Depends(authorized)],
             summary="The predicted frames of a chunk asked with return_future (geact_proto.PredictedFrames)",
             responses={404: {"description": "not a chunk of the last ones asked with return_future"},
                        503: {"description": "the decode failed, or is still running after wait_s "
                                             "(the envelope names stage 'decode')"}})
    async def futures(request: Request, chunk_id: str, wait_s: float = 5.0) -> Response:
        gw = gateway(request)
        if not 0 <= wait_s <= 30:
            raise ValidationFailure("wait_s", "seconds in [0, 30]", describe(wait_s))
        result = await gw.futures.get(chunk_id, wait_s)
        msgpack_out = wants_msgpack(request.headers.get("accept"))
        enc = encode_png if msgpack_out else png_base64  # PNG bytes in msgpack, base64 PNG in JSON
        frames = await asyncio.get_running_loop().run_in_executor(
            gw.executor, lambda: {v: [enc(f) for f in fs] for v, fs in result.frames.items()})
        out = result.model_copy(update={"frames": frames})
        metrics.requests.labels("/futures/{chunk_id}", "200").inc()
        if msgpack_out:
            return Response(out.packb(), media_type=MSGPACK)
        return JSONResponse(out.to_json_dict())

    @app.get("/healthz", summary="The gateway process is up (no dependency checks)")
    async def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", summary="200 only when every stage has a live worker")
    async def readyz(request: Request) -> Response:
        gw = gateway(request)
        snap = gw.replicas.snapshot()
        for stage, ids in snap.items():
            metrics.live_workers.labels(stage).set(len(ids))
        missing = gw.replicas.missing()
        if missing:
            err = StageUnavailable(f"no live worker for stage(s) {missing}", stage=missing[0])
            body = dict(error_body(err), ready=False, missing=missing, workers=snap)
            return JSONResponse(body, status_code=503)
        return JSONResponse({"ready": True, "missing": [], "workers": snap})

    @app.get("/metadata", dependencies=[Depends(authorized)], summary="geact_proto.Metadata")
    async def metadata(request: Request) -> dict:
        model = await gateway(request).model_name()
        return Metadata.default(model=model, action_key=ACTION_KEY_TEMPLATE,
                                observation_key=OBSERVATION_KEY_TEMPLATE).to_wire()

    @app.get("/metrics", dependencies=[Depends(authorized)], summary="Prometheus metrics")
    async def prometheus(request: Request) -> Response:
        for stage, ids in gateway(request).replicas.snapshot().items():
            metrics.live_workers.labels(stage).set(len(ids))
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    add_console_routes(app, token=settings.api_token, gateway=gateway)
    return app

