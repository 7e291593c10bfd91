"""FastAPI gateway, built by `create_app(settings)`; everything (Zenoh session, liveliness
tracking, the observation subscriber, the thread pool) is created in `lifespan` and closed
there, so importing this module does nothing and tests can build several apps.

The pieces: routes.py (the API's router) and console/routes.py (the console's), deps.py (how a
route gets the lifespan's state), error_handlers.py (every failure -> the envelope), gateway.py
(that state, and one request end to end), server.py (uvicorn with the drain on SIGTERM).
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING

from fastapi import FastAPI

from geact_proto import ProtocolError
from geact_proto.zconfig import open_session

from services.gateway import error_handlers
from services.gateway.console.routes import router as console_router
from services.gateway.gateway import Gateway
from services.gateway.metrics import Metrics
from services.gateway.observations import ObservationServer
from services.gateway.request import ActRequest
from services.gateway.routes import router
from services.gateway.settings import GatewaySettings

if TYPE_CHECKING:
    from services.gateway.openpi import OpenpiSettings


def _serve_observations(gw: Gateway) -> ObservationServer:
    """Zenoh-native robots (observations.py): the same `Gateway.act` as POST /act, counted apart."""
    metrics = gw.metrics

    async def handle(req: ActRequest) -> bytes:
        chunk = await gw.act(req, publish=False)
        metrics.requests.labels("zenoh_observation", "ok").inc()
        return chunk.packb()

    def on_error(e: BaseException) -> None:
        code = e.envelope.code.value if isinstance(e, ProtocolError) else "internal"
        metrics.requests.labels("zenoh_observation", code).inc()

    return ObservationServer(gw.session, asyncio.get_running_loop(), gw.settings.max_observation_bytes, handle,
                             on_error, executor=gw.executor, admission=gw.admission).start()


def create_app(settings: GatewaySettings, openpi: OpenpiSettings | None = None) -> FastAPI:
    """`openpi`: also serve the openpi websocket protocol on its own port (services/gateway/openpi.py)."""
    # Made here, not in the lifespan: the error handlers, installed with the app, count into it.
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        with open_session(settings.bus()) as session:
            gw = Gateway(settings, session, metrics)
            if settings.serve_observations:
                gw.observations = _serve_observations(gw)
            app.state.gateway = gw  # read by deps.get_gateway only (and server.serve_http's drain)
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
    error_handlers.install(app, metrics)
    app.include_router(router)
    app.include_router(console_router)
    return app
