"""Worker runtime: one process per worker kind (`grounding`, `svp`, `idm`: geact_proto.PIPELINE's WORKER_STAGES).

Threads, and why:
  * one receiver thread per channel queryable (a callback queryable serves one query at a time
    and hangs the interpreter at exit, docs/design.md section 3): it decodes and checks the request
    and answers bad ones at once with a typed error, so one bad request never costs a batch;
  * one compute thread: the model is not re-entrant and torch already uses its own threads;
    it takes batches from the Batcher and answers every query it took (never a silent reply).
    Nothing a request contains may end it: a failure is that request's error reply.
Counts (served, errors) are Prometheus counters (services/worker_metrics.py), updated from all of
these threads; `--metrics-port` serves them.
Shutdown (SIGTERM/SIGINT): liveliness tokens first (the gateway stops routing here), then the
queryables (receivers drain their channels), then the batcher drains, then the session closes.
"""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import sys
import threading
import time
from typing import Any

import msgpack

from geact_proto import (
    OFF_ACTION_PATH,
    NotFound,
    ProtocolError,
    Stage,
    StageUnavailable,
    ValidationFailure,
    error_packb,
    liveliness_key,
    spec_of,
)
from geact_proto.zconfig import open_session

from services.batching import Batcher, Pending
from services.worker_metrics import WorkerMetrics
from services.worker_settings import AUTOCAST_DTYPES, WorkerSettings
from services.zrpc import health_key, replica_key

log = logging.getLogger("geact.worker")
SIDE_NICE = 19  # niceness of the thread computing stages off the action path (decode)


def load_policy(settings: WorkerSettings):
    """Build only this worker's components (a grounding worker never allocates the SVP)."""
    import torch

    from geact_server.policy import Policy

    torch.set_num_threads(settings.torch_threads)
    comps = sorted({spec_of(s).component for s in settings.stages})
    if settings.preset is None and settings.checkpoint is None:
        raise ValueError("WorkerSettings: no preset or checkpoint to serve (`geact worker` resolves the shipped one)")
    if settings.checkpoint is not None:
        policy = Policy.from_checkpoint(settings.checkpoint, components=comps)
    else:
        # live heads: an untrained model served with zero output layers answers every request with
        # its noise, whatever it is sent (Policy.from_preset says why)
        policy = Policy.from_preset(settings.preset, seed=settings.seed, components=comps, live_heads=True)
    policy = policy.to(settings.device).set_runtime(settings.runtime)
    # before warm_up: a compiled runtime compiles the graphs of the dtype it will serve
    cast = AUTOCAST_DTYPES[settings.dtype]
    policy.autocast_dtype = getattr(torch, cast) if cast else None
    # Every runtime warms up before the liveliness token, so no robot's first request pays for it: a
    # compiled one compiles here (inside a request it would outlast the stage timeout), the others
    # allocate their buffers and caches (benchmarks/latency.py prints the first served call).
    if policy.runtime.compile:
        log.info("%s: compiling (runtime %s) ...", settings.kind, settings.runtime)
    log.info("%s: warmed up in %.1f s (runtime %s)", settings.kind, policy.warm_up(), settings.runtime)
    return policy


def _reply(query: Any, payload: bytes, meta: dict[str, Any] | None = None) -> None:
    """Answer and finalize a query; a query left unfinalized makes the caller wait its timeout."""
    try:
        att = msgpack.packb(meta) if meta else None
        query.reply(query.key_expr, payload, attachment=att)
    except Exception:  # the caller may have given up (timeout): nothing left to tell it
        log.debug("reply to %s failed", query.key_expr, exc_info=True)
    finally:
        query.drop()


class Worker:
    """Serves its kind's stages on an open session; `stop()` is graceful and idempotent."""

    def __init__(self, settings: WorkerSettings, policy: Any = None):
        from services.handlers import HANDLERS

        self.settings = settings
        self.worker_id = settings.resolved_id()
        self.policy = policy if policy is not None else load_policy(settings)
        self.handlers = {s: HANDLERS[s](self.policy) for s in settings.stages}
        self.batcher = Batcher(settings.batch)
        # Decoding predicted frames is off the action path (the chunk never waits for it), so it
        # gets its own queue and compute thread: an encode or plan never queues behind a decode.
        self.side_batcher = Batcher(settings.batch) if any(s in OFF_ACTION_PATH for s in self.handlers) else None
        self._threads: list[threading.Thread] = []
        self._queryables: list[Any] = []
        self._tokens: list[Any] = []
        self._stopped = threading.Event()
        self._started = time.time()
        self.metrics = WorkerMetrics(self.worker_id, settings.kind, [s.value for s in settings.stages],
                                     model=getattr(self.policy, "model_name", "unknown"),
                                     queued=lambda: self.queued)
        self.metrics_port: int | None = None

    @property
    def served(self) -> int:
        return self.metrics.total("served")

    @property
    def errors(self) -> int:
        return self.metrics.total("errors")

    # -- lifecycle -------------------------------------------------------------------------

    def start(self, session: Any) -> Worker:
        import zenoh

        if self.settings.metrics_port is not None:  # first: a port in use fails before anything is declared
            self.metrics_port = self.metrics.serve(self.settings.metrics_port, self.settings.metrics_host)
            log.info("worker %s: metrics on http://%s:%d/metrics", self.worker_id, self.settings.metrics_host,
                     self.metrics_port)

        for stage in self.handlers:
            q = session.declare_queryable(replica_key(stage.value, self.worker_id), zenoh.handlers.FifoChannel(1024))
            self._queryables.append(q)
            self._spawn(f"recv-{stage.value}", self._receive, q.handler, stage)
        hq = session.declare_queryable(health_key(self.worker_id), zenoh.handlers.FifoChannel(64))
        self._queryables.append(hq)
        self._spawn("health", self._health, hq.handler)
        self._spawn("compute", self._compute, self.batcher)
        if self.side_batcher is not None:
            self._spawn("compute-side", self._compute, self.side_batcher, SIDE_NICE)
        # Tokens last: the gateway routes here only once every queryable exists.
        self._tokens = [session.liveliness().declare_token(liveliness_key(s, self.worker_id)) for s in self.handlers]
        log.info("worker %s serving %s", self.worker_id, [s.value for s in self.handlers])
        return self

    def _spawn(self, name: str, fn, *args) -> None:
        t = threading.Thread(target=fn, args=args, name=f"{self.worker_id}-{name}", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        if self._stopped.is_set():
            return
        self._stopped.set()
        for tok in self._tokens:
            tok.undeclare()
        for q in self._queryables:
            q.undeclare()  # closes the channel: each receiver drains what is queued, then ends
        deadline = time.monotonic() + self.settings.drain_timeout_s
        receivers = [t for t in self._threads if "-compute" not in t.name]
        for t in receivers:
            t.join(max(0.0, deadline - time.monotonic()))
        for b in (self.batcher, self.side_batcher):
            if b is not None:
                b.close()  # compute finishes the in-flight batches, then exits
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        self.metrics.close()
        log.info("worker %s stopped (served %d, errors %d)", self.worker_id, self.served, self.errors)

    # -- threads ---------------------------------------------------------------------------

    def _error(self, query: Any, err: BaseException, stage: Stage) -> None:
        code = err.envelope.code.value if isinstance(err, ProtocolError) else "internal"
        self.metrics.errors.labels(stage.value, code).inc()
        try:
            payload = error_packb(err, stage=stage.value)
        except Exception:  # an error that cannot be encoded still gets an answer
            log.exception("stage %s: could not encode an error reply", stage.value)
            payload = error_packb(RuntimeError(f"{type(err).__name__} (unencodable message)"), stage=stage.value)
        _reply(query, payload, {"worker": self.worker_id})

    def _receive(self, channel: Any, stage: Stage) -> None:
        handler = self.handlers[stage]
        while True:
            try:
                query = channel.recv()
            except Exception:  # channel closed by undeclare
                return
            t_recv = time.perf_counter()
            try:
                payload = query.payload
                if payload is None:
                    raise ValidationFailure("payload", f"a msgpack {handler.request_type.__name__}", "no payload")
                req = handler.request_type.unpackb(payload.to_bytes(), max_bytes=self.settings.max_request_bytes)
                handler.check(req)
                key = handler.batch_key(req)
            except ProtocolError as e:
                self._error(query, e, stage)
                continue
            except Exception as e:  # a bug in a check: still a typed reply, and logged
                log.exception("stage %s: request check failed", stage.value)
                self._error(query, e, stage)
                continue
            # `is not None`, not truthiness: a Batcher has __len__, so an empty side queue is falsy, and
            # every decode went to the action path's queue (found by benchmarks/latency.py: a call with
            # futures waited ~330 ms for the previous call's decode before its encode started)
            side = stage in OFF_ACTION_PATH and self.side_batcher is not None
            batcher = self.side_batcher if side else self.batcher
            if batcher.closed:  # only after a receiver outlived the drain timeout
                closing = StageUnavailable(f"worker {self.worker_id} is shutting down", stage=stage.value)
                self._error(query, closing, stage)
                continue
            # A robot's newer decode replaces its older one still queued: back to back with futures a
            # decode (~0.5 s of a core at nice 19 on small) falls behind the chunks, and frames of a plan the robot
            # has left are worth less than the next one's. The replaced request is answered, not dropped.
            robot = getattr(req, "robot_id", None) if side else None
            for old in batcher.put(Pending(stage, key, req, query, t_recv, supersede=robot)):
                self._error(old.query, NotFound(f"predicted frames of robot {robot!r} superseded by its newer chunk's "
                                                "before their decode started; fetch the newer chunk's frames",
                                                stage=stage.value), stage)

    @property
    def queued(self) -> int:
        return len(self.batcher) + (len(self.side_batcher) if self.side_batcher is not None else 0)

    def _compute(self, batcher: Batcher, nice: int = 0) -> None:
        if nice and sys.platform == "linux":
            # Linux niceness is per thread: the decode thread yields the cores to the action path
            # (docs/serving.md, "Predicted frames": benchmarks/latency.py's futures on / off ratio).
            try:
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
            except OSError:
                log.warning("could not lower the priority of the %s thread", threading.current_thread().name)
        while True:
            batch = batcher.next_batch()
            if batch is None:
                return
            answered: set[int] = set()
            try:
                self._compute_batch(batch, answered)
            except Exception as e:  # a bug past every guard below: answer the rest, log, keep computing
                log.exception("stage %s: batch of %d failed unexpectedly", batch[0].stage.value, len(batch))
                for i, p in enumerate(batch):
                    if i not in answered:
                        self._error(p.query, e, p.stage)

    def _compute_batch(self, batch: list[Pending], answered: set[int]) -> None:
        """Run one batch, adding each answered request's index in `batch` to `answered`."""
        stage = batch[0].stage
        handler = self.handlers[stage]
        ok: list[int] = []
        for i, p in enumerate(batch):
            try:
                handler.check_serial(p.request)
                ok.append(i)
            except Exception as e:
                if not isinstance(e, ProtocolError):
                    log.exception("stage %s: request check failed", stage.value)
                answered.add(i)
                self._error(p.query, e, stage)
        if not ok:
            return
        t0 = time.perf_counter()
        try:
            results = list(handler.run([batch[i].request for i in ok]))
            if len(results) != len(ok):
                raise RuntimeError(f"stage {stage.value} returned {len(results)} results for {len(ok)} requests")
        except Exception as e:
            if not isinstance(e, ProtocolError):
                log.exception("stage %s: batch of %d failed", stage.value, len(ok))
            results = [e] * len(ok)
        compute_ms = (time.perf_counter() - t0) * 1e3
        for i, res in zip(ok, results, strict=True):
            p = batch[i]
            if isinstance(res, BaseException):  # the batch failed, or this request's own output did
                answered.add(i)
                self._error(p.query, res, stage)
                continue
            queue_ms = (t0 - p.t_recv) * 1e3
            res = res.model_copy(update={"timing_ms": {stage.value: compute_ms, f"{stage.value}.queue": queue_ms}})
            payload = res.packb()  # before `answered`: if this raises, _compute answers with the error
            answered.add(i)
            self.metrics.served.labels(stage.value).inc()
            _reply(p.query, payload, {"worker": self.worker_id, "batch": len(ok),
                                      "compute_ms": compute_ms, "queue_ms": queue_ms})

    def health(self) -> dict[str, Any]:
        # execute_n, dt and embodiments: the loaded model's schedule and the robots its config serves,
        # which the gateway puts in every chunk and in /metadata, and holds every observation to
        # (services/gateway/served_model.py); it has no numbers of its own
        cfg = self.policy.cfg
        return {"worker_id": self.worker_id, "kind": self.settings.kind, "stages": [s.value for s in self.handlers],
                "model": self.policy.model_name, "execute_n": cfg.schedule.execute_n, "dt": cfg.schedule.dt,
                "embodiments": list(cfg.embodiments),
                "pid": os.getpid(), "uptime_s": time.time() - self._started,
                "served": self.served, "errors": self.errors, "queued": self.queued,
                "stopping": self._stopped.is_set()}

    def _health(self, channel: Any) -> None:
        while True:
            try:
                query = channel.recv()
            except Exception:
                return
            _reply(query, msgpack.packb(self.health()))


def run_worker(settings: WorkerSettings, stop: threading.Event | None = None) -> int:
    """Process entry: load, serve until SIGTERM/SIGINT (or `stop`), shut down cleanly, return 0."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 PID`: dump stacks
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    worker = Worker(settings)
    with open_session(settings.bus()) as session:
        worker.start(session)
        print(f"geact worker {worker.worker_id} ready: stages {[s.value for s in settings.stages]}", flush=True)
        try:
            while not stop.wait(0.5):
                pass
        finally:
            # A graceful stop is bounded: past the drain timeout (+5 s to close) exit hard,
            # so a supervisor never waits on a wedged worker.
            _watchdog(settings.drain_timeout_s + 5.0)
            worker.stop()
    return 0


def _watchdog(seconds: float) -> None:
    def fire() -> None:
        log.error("shutdown took more than %.0f s: exiting now", seconds)
        os._exit(1)
    t = threading.Timer(seconds, fire)
    t.daemon = True
    t.start()
