"""The gateway's live state: one `Gateway` per app, built in the app's lifespan (app.py) and handed
to the routes through `deps.GatewayDep`. It owns what outlives a request (the Zenoh session's
users: replica tracking, the orchestrator, the thread pools, the console, the futures store) and
runs one request end to end (`act`), whichever front door it came through (HTTP, Zenoh, openpi).
"""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from geact_proto import (
    ACTION_KEY_TEMPLATE,
    IMAGE_SIZE,
    OBSERVATION_KEY_TEMPLATE,
    ActionChunk,
    Metadata,
    Observation,
    PredictedFrames,
    action_key,
    futures_key,
    get_embodiment,
)

from services.gateway.admission import Admission
from services.gateway.console import ConsoleStore
from services.gateway.futures import FutureStore
from services.gateway.metrics import Metrics
from services.gateway.observations import ObservationServer
from services.gateway.orchestrator import Orchestrator
from services.gateway.replicas import ReplicaTracker
from services.gateway.request import ActRequest
from services.gateway.served_model import ServedModel, ask_served_model
from services.gateway.settings import GatewaySettings

log = logging.getLogger("geact.gateway")
DISTRIBUTIONS = ("geact", "geact-proto")  # what /metadata's `versions` names (as `geact --version`)


@lru_cache(maxsize=1)
def installed_versions() -> dict[str, str]:
    """The server's package versions: a client tells which release it talks to (CHANGELOG.md)."""
    out = {}
    for dist in DISTRIBUTIONS:
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:  # run from a source tree that was never installed
            out[dist] = "not installed"
    return out


class Gateway:
    """The live state the routes use; built in lifespan."""

    def __init__(self, settings: GatewaySettings, session: Any, metrics: Metrics):
        self.settings = settings
        self.session = session
        self.metrics = metrics
        self.executor = ThreadPoolExecutor(settings.zenoh_threads, thread_name_prefix="zget")
        self.replicas = ReplicaTracker().start(session)
        self.orchestrator = Orchestrator(session, self.replicas, settings.timeouts, metrics, self.executor)
        self.observations: ObservationServer | None = None
        self.admission = Admission()  # requests in flight; the drain on SIGTERM (server.serve_http)
        # The console keeps the latest request per robot (references, no copies) and encodes its
        # thumbnails in a thread of its own, so a busy browser never competes with stage hops.
        self.console = (ConsoleStore(settings.console_robots, settings.console_window_s)
                        if settings.console_robots > 0 else None)
        self.console_pool = ThreadPoolExecutor(1, thread_name_prefix="console")
        self.futures = FutureStore(settings.futures_kept)  # predicted frames by chunk_id (GET /futures)
        # The live workers a request has gone through every stage of (warm_state); None: not yet.
        self._warm_for: tuple | None = None
        self._warming: asyncio.Future | None = None

    def close(self) -> None:
        if self._warming is not None:
            self._warming.cancel()
        if self.observations is not None:
            self.observations.stop()
        self.replicas.stop()
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.console_pool.shutdown(wait=False, cancel_futures=True)

    async def served_model(self) -> ServedModel | None:
        """The model the workers run, from a health reply (asked again until one answers)."""
        if self.orchestrator.model is None:
            self.orchestrator.model = await asyncio.get_running_loop().run_in_executor(
                self.executor, ask_served_model, self.session)
        return self.orchestrator.model

    def warm_state(self) -> bool:
        """True once requests of the gateway's own have gone through every live worker of every stage
        since that set last changed; else starts them in the background (one round at a time) and
        returns False.

        Each worker warms its model up at start, but the stack's first request still paid 0.6-2.1 s in
        the hops (docs/serving.md, "Latency": the first plan hop alone 138-1633 ms against 2 ms
        steady), so /readyz says ready only after a request of its own has taken every route."""
        snap = tuple(sorted((stage, tuple(ids)) for stage, ids in self.replicas.snapshot().items()))
        if snap == self._warm_for:
            return True
        if self._warming is None or self._warming.done():
            self._warming = asyncio.ensure_future(self._warm_up(snap))
        return False

    async def _warm_up(self, snap: tuple) -> None:
        t0 = time.perf_counter()
        try:
            served = await self.served_model()
            spec = get_embodiment(served.embodiments[0] if served is not None else "aloha")
            # as many at once as the most replicated stage has replicas: each pick takes the replica with
            # the fewest requests in flight, so every replica of every stage gets one
            n = max((len(ids) for _, ids in snap), default=1)
            images = {v: np.zeros((*IMAGE_SIZE, 3), np.uint8) for v in spec.views}
            await asyncio.gather(*(self.orchestrator.act(
                Observation(embodiment=spec.name, instruction="warm up", robot_id=f"warm-up-{i}", images=images,
                            state=np.zeros(spec.dof, np.float32)), False) for i in range(n)))
        except Exception as e:  # a worker not answering yet, or failing: /readyz stays 503 and asks again
            log.warning("warm-up request through every stage failed (%s: %s); /readyz will try again",
                        type(e).__name__, e)
            return
        self._warm_for = snap
        log.info("warm-up request through every stage took %.0f ms", (time.perf_counter() - t0) * 1e3)

    async def metadata(self) -> Metadata:
        """GET /metadata and openpi's metadata frame: the chunk cadence and the embodiments are the
        served model's, and the protocol's defaults (every registered embodiment) only until a
        worker has reported them."""
        served = await self.served_model()
        common = dict(action_key=ACTION_KEY_TEMPLATE, observation_key=OBSERVATION_KEY_TEMPLATE,
                      versions=installed_versions())
        if served is None:
            return Metadata.default(model=self.settings.model_name or "unknown", **common)
        return Metadata.default(model=served.name, execute_n=served.schedule.execute_n, dt=served.schedule.dt,
                                embodiments=served.embodiments, **common)

    async def act(self, req: ActRequest, *, publish: bool, parse_ms: float | None = None) -> ActionChunk:
        """`parse_ms`: what decoding the body cost the caller (HTTP, openpi), for the console.
        With return_future the chunk comes back at once and its predicted frames follow
        (`_follow`: GET /futures/{chunk_id} and the robot's futures key)."""
        t0 = time.perf_counter()
        with self.admission.admit():  # 503 at once while the gateway shuts down
            served = await self.served_model()
            if served is not None:  # else the orchestrator answers 503 (no report: no cadence either)
                served.check_embodiment(req.observation.embodiment)  # before any stage costs anything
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

    def _follow(self, chunk: ActionChunk, decode: asyncio.Future, t0: float) -> None:
        """When the decode started beside the IDM finishes: keep its frames for GET /futures, show
        them in the console, publish them on the robot's futures key. Runs on the event loop."""
        chunk_id, robot_id = chunk.chunk_id, chunk.robot_id
        self.futures.expect(chunk_id)

        def done(task: asyncio.Future) -> None:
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
