"""One /act request over the workers, in geact_proto.PIPELINE's order: its ACTION_WAVES one after
the other, the stages of a wave concurrently (grounding || encode, then plan, then idm), and
decode, off the action path, started as soon as the results it reads are in (beside the idm) when
predicted frames are asked for, the chunk never waiting for it. What is decided here is only how
each stage's request is made from the observation and the results the table says it reads
(`REQUESTS`); the chunk is geact_proto.assemble_chunk's, at the served model's schedule.

Each hop has a deadline (its stage timeout). Inside it the call goes to one live replica and,
if that replica is gone (zero replies), answers UNAVAILABLE/INTERNAL or times out, to the next
one; when none is left the error names the stage, so the client sees 503 "idm" rather than a hang.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from geact_proto import (
    ACTION_WAVES,
    ActionChunk,
    DecodeRequest,
    EncodeRequest,
    ErrorCode,
    GroundingRequest,
    IdmRequest,
    Observation,
    PlanRequest,
    ProtocolError,
    Stage,
    StageRequest,
    StageResult,
    StageTimeout,
    StageUnavailable,
    assemble_chunk,
    reads_of,
    spec_of,
)

from services.gateway.metrics import Metrics
from services.gateway.replicas import ReplicaTracker
from services.gateway.served_model import ServedModel
from services.gateway.settings import StageTimeouts
from services.zrpc import query, replica_key

log = logging.getLogger("geact.gateway")
RETRYABLE = {ErrorCode.UNAVAILABLE, ErrorCode.TIMEOUT, ErrorCode.INTERNAL}

# Each stage's request, from the observation and the results it reads (geact_proto.reads_of gives
# it those and no others, so a field taken from a result the table does not list fails at once).
REQUESTS: Mapping[Stage, Callable[[Observation, Mapping[Stage, Any]], StageRequest]] = {
    Stage.GROUNDING: lambda obs, _: GroundingRequest(instruction=obs.instruction, image=obs.images[obs.head_view]),
    Stage.ENCODE: lambda obs, _: EncodeRequest(images=obs.stacked_images()),
    Stage.PLAN: lambda _, r: PlanRequest(latents=r[Stage.ENCODE].latents, states=r[Stage.GROUNDING].states,
                                         mask=r[Stage.GROUNDING].mask),
    Stage.IDM: lambda obs, r: IdmRequest(embodiment=obs.embodiment, latents=r[Stage.ENCODE].latents,
                                         future=r[Stage.PLAN].future, state=obs.state, execution=obs.execution),
    Stage.DECODE: lambda obs, r: DecodeRequest(latents=r[Stage.PLAN].future, robot_id=obs.robot_id),
}


class Orchestrator:
    def __init__(self, session: Any, replicas: ReplicaTracker, timeouts: StageTimeouts, metrics: Metrics,
                 executor: ThreadPoolExecutor):
        self.session = session
        self.replicas = replicas
        self.timeouts = timeouts
        self.metrics = metrics
        self.executor = executor
        # what the workers serve: name and chunk cadence (Gateway.served_model, their health replies)
        self.model: ServedModel | None = None

    async def call(self, stage: Stage, req: Any, result_type: type, timing: dict[str, float]) -> Any:
        loop = asyncio.get_running_loop()
        payload = req.packb()
        timeout = self.timeouts.of(stage)
        deadline = time.monotonic() + timeout
        tried: set[str] = set()
        last: ProtocolError | None = None
        while True:
            left = deadline - time.monotonic()
            wid = self.replicas.pick(stage, tried) if left > 0 else None
            if wid is None:
                err = last or (StageTimeout(f"stage {stage.value!r} did not answer within {timeout:.2f} s",
                                            stage=stage.value) if left <= 0 else
                               StageUnavailable(f"no live worker serves stage {stage.value!r}", stage=stage.value))
                self.metrics.errors.labels(err.envelope.code.value, stage.value).inc()
                raise err
            if tried:
                self.metrics.retries.labels(stage.value).inc()
            tried.add(wid)
            self.replicas.begin(stage, wid)
            try:
                reply = await loop.run_in_executor(
                    self.executor, functools.partial(query, self.session, replica_key(stage.value, wid), payload,
                                                     timeout_s=left, stage=stage.value))
                result = result_type.unpackb(reply.payload)  # raises the worker's typed error
            except ProtocolError as e:
                if e.envelope.code not in RETRYABLE:
                    self.metrics.errors.labels(e.envelope.code.value, stage.value).inc()
                    raise
                log.warning("stage %s on %s failed (%s): trying another replica", stage.value, wid, e)
                self.replicas.suspect(stage, wid)
                last = e
                continue
            finally:
                self.replicas.end(stage, wid)
            compute = float(reply.meta.get("compute_ms", result.timing_ms.get(stage.value, 0.0)))
            queued = float(reply.meta.get("queue_ms", result.timing_ms.get(f"{stage.value}.queue", 0.0)))
            timing[stage.value] = compute
            timing[f"{stage.value}.queue"] = queued
            timing[f"{stage.value}.hop"] = max(0.0, reply.rtt_ms - compute - queued)  # Zenoh + codec
            self.metrics.stage_seconds.labels(stage.value).observe(reply.rtt_ms / 1e3)
            self.metrics.stage_compute_seconds.labels(stage.value).observe(compute / 1e3)
            if "batch" in reply.meta:
                self.metrics.batch_size.labels(stage.value).observe(float(reply.meta["batch"]))
            return result

    async def act(self, obs: Observation, return_future: bool = False
                  ) -> tuple[ActionChunk, asyncio.Future | None]:
        """-> (the chunk, as soon as the IDM answers; the decode of its predicted frames still
        running, as a task giving (uint8 arrays per view, decode timings), or None when not asked)."""
        t0 = time.perf_counter()
        timing: dict[str, float] = {}
        results: dict[Stage, StageResult] = {}
        decode = None
        try:
            for wave in ACTION_WAVES:
                if return_future and decode is None and all(r in results for r in spec_of(Stage.DECODE).reads):
                    # Started now, beside this wave; the chunk does not wait for it (the frames follow by chunk_id).
                    decode = asyncio.ensure_future(self._decode(obs, results))
                calls = [self.call(s, REQUESTS[s](obs, reads_of(s, results)), spec_of(s).result, timing)
                         for s in wave]
                results.update(zip(wave, await _gather_in_order(*calls), strict=True))
            if return_future and decode is None:  # it reads the last wave's results
                decode = asyncio.ensure_future(self._decode(obs, results))
            served = self.model
            if served is None:
                # The protocol's default cadence is not this model's: a robot would execute the wrong
                # number of actions at the wrong rate. Rare (health answers in ms); the client retries.
                raise StageUnavailable("no worker has reported the model it serves (its health reply), so this "
                                       "chunk's execute_n and dt are unknown", stage=Stage.IDM.value)
        except BaseException:
            if decode is not None:
                decode.cancel()  # no chunk, so nobody can ask for its frames
            raise
        timing["total"] = (time.perf_counter() - t0) * 1e3
        chunk = assemble_chunk(results[Stage.IDM], served.schedule, model=served.name, timing_ms=timing,
                               robot_id=obs.robot_id)
        return chunk, decode

    async def _decode(self, obs: Observation, results: Mapping[Stage, StageResult]
                      ) -> tuple[dict[str, list[np.ndarray]], dict]:
        """-> (uint8 frames per view, the decode hop's timings)."""
        timing: dict[str, float] = {}
        req = REQUESTS[Stage.DECODE](obs, reads_of(Stage.DECODE, results))
        decoded = await self.call(Stage.DECODE, req, spec_of(Stage.DECODE).result, timing)
        return {v: list(decoded.frames[i]) for i, v in enumerate(obs.spec.views)}, timing


async def _gather_in_order(*aws):
    """Run concurrently; on failure raise the error of the earliest stage in pipeline order
    (deterministic messages), after every call has finished (no orphaned hops)."""
    results = await asyncio.gather(*aws, return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            raise r
    return results
