"""What the live console shows, kept bounded and off the request path.

`record()` is all a request pays: it keeps *references* to the arrays the request already
decoded (views, predicted frames, actions) and appends one timing sample; it copies, encodes and
computes nothing. JPEG thumbnails are encoded only when a browser asks for one (`image()`, in the
console's own thread) and cached on the entry they belong to, so they die with it.

Bounds: the latest entry per robot for at most `max_robots` robots (least recently updated one
evicted), and per robot the timing samples of the last `window_s` seconds (at most `max_samples`).
"""

from __future__ import annotations

import asyncio
import io
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geact_proto import (
    DENSE_KEYFRAME_OFFSETS,
    IMAGE_SIZE,
    PIPELINE,
    SPARSE_ACTIONS,
    Stage,
    get_embodiment,
    percentiles,
)

# Display order of the timing rows (geact_proto.PIPELINE's); `total` last. Parse is the gateway's body decode.
TIMING_STAGES = ("parse", *(s.stage.value for s in PIPELINE))
# eq. 6: the 4 dense keyframes ("+13" .. "+52") and the 2 sparse ones ("intent 1", "intent 2")
FUTURE_LABELS = (*(f"+{o}" for o in DENSE_KEYFRAME_OFFSETS), *(f"intent {k}" for k in range(1, SPARSE_ACTIONS + 1)))
VIEW_JPEG = dict(quality=82)
THUMB_SIZE = (IMAGE_SIZE[1] // 2, IMAGE_SIZE[0] // 2)  # W x H of a predicted-frame thumbnail: half a view


@dataclass
class Entry:
    """The latest request of one robot. Arrays are the request's own (never written to)."""

    seq: int
    robot_id: str
    embodiment: str
    instruction: str
    wall_time: float
    views: dict[str, np.ndarray]
    future: dict[str, list[Any]] | None
    actions: np.ndarray
    execute_n: int
    dt: float
    chunk_id: str
    model: str
    timing: dict[str, float]
    jpeg: dict[tuple, bytes] = field(default_factory=dict)  # lazily encoded thumbnails
    # The chunk whose imagined frames `future` holds: frames follow their chunk (decoded after it
    # is answered), so until this request's arrive the entry shows the newest ones there are.
    future_chunk: str | None = None
    # real-time chunking: what the robot said it was executing (frozen rows, rows sent, beta, its chunk)
    execution: dict | None = None

    def summary(self) -> dict:
        emb = get_embodiment(self.embodiment)
        return {
            "robot_id": self.robot_id, "seq": self.seq, "embodiment": self.embodiment,
            "instruction": self.instruction, "time": self.wall_time, "chunk_id": self.chunk_id,
            "model": self.model, "views": list(self.views),
            "future": ({v: len(fs) for v, fs in self.future.items()} if self.future else None),
            "future_chunk": self.future_chunk, "future_is_own": self.future_chunk == self.chunk_id,
            "future_labels": list(FUTURE_LABELS),
            "actions": np.round(np.asarray(self.actions, dtype=np.float64), 4).tolist(),
            "joint_names": list(emb.joint_names) if len(emb.joint_names) == self.actions.shape[1]
            else [f"j{i}" for i in range(self.actions.shape[1])],
            "execute_n": self.execute_n, "dt": self.dt, "timing": waterfall(self.timing),
            "execution": self.execution,
        }


def waterfall(t: dict[str, float]) -> dict:
    """Per stage: start offset and compute/queue/hop durations (ms) of one request.

    The gateway runs parse, then each stage of geact_proto.PIPELINE once the stages it reads are
    done (grounding || encode, then plan, then idm || decode), so a row starts where the last of
    those ends; a stage missing from `t` takes no time. `total` is the gateway's own end to end.
    """
    def part(stage: str) -> dict:
        c, q, h = (float(t.get(k, 0.0)) for k in (stage, f"{stage}.queue", f"{stage}.hop"))
        return {"compute": c, "queue": q, "hop": h, "ms": c + q + h}

    rows: dict[str, dict] = {}
    parse = float(t.get("parse", 0.0))
    if "parse" in t:
        rows["parse"] = {"start": 0.0, "compute": parse, "queue": 0.0, "hop": 0.0, "ms": parse}
    ends: dict[Stage, float] = {}
    for spec in PIPELINE:
        start = max((ends[r] for r in spec.reads), default=parse)
        ends[spec.stage] = start
        if spec.stage.value in t:
            rows[spec.stage.value] = dict(part(spec.stage.value), start=start)
            ends[spec.stage] += rows[spec.stage.value]["ms"]
    end = max((r["start"] + r["ms"] for r in rows.values()), default=0.0)
    total = float(t.get("total", end))
    return {"rows": rows, "total": max(total, end)}


def stage_ms(t: dict[str, float]) -> dict[str, float]:
    """One sample for the percentiles: each stage's whole hop (compute + queue + hop) and total."""
    out = {s: float(t.get(s, 0.0)) + float(t.get(f"{s}.queue", 0.0)) + float(t.get(f"{s}.hop", 0.0))
           for s in TIMING_STAGES if s in t}
    if "total" in t:
        out["total"] = float(t["total"])
    return out


def _execution(obs: Any) -> dict | None:
    ex = getattr(obs, "execution", None)
    if ex is None:
        return None
    return {"frozen": int(ex.delay_steps), "remaining": int(ex.remaining_actions.shape[0]),
            "guided": int(ex.guided_rows), "max_guidance": float(ex.max_guidance), "prev_chunk_id": ex.prev_chunk_id,
            "jacobian": ex.jacobian}


def _jpeg(arr: Any, size: tuple[int, int] | None = None) -> bytes:
    from PIL import Image

    if isinstance(arr, (bytes, bytearray)):  # an encoded PNG (predicted frames from an encoder)
        img = Image.open(io.BytesIO(arr)).convert("RGB")
    else:
        img = Image.fromarray(np.ascontiguousarray(arr))
    if size is not None and img.size != size:
        img = img.resize(size, Image.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", **VIEW_JPEG)
    return buf.getvalue()


class ConsoleStore:
    def __init__(self, max_robots: int = 8, window_s: float = 60.0, max_samples: int = 4096):
        if max_robots < 1 or window_s <= 0 or max_samples < 1:
            raise ValueError("ConsoleStore: expected max_robots >= 1, window_s > 0, max_samples >= 1")
        self.max_robots, self.window_s, self.max_samples = max_robots, window_s, max_samples
        self._lock = threading.Lock()
        self._entries: OrderedDict[str, Entry] = OrderedDict()
        self._previous: dict[str, Entry] = {}  # each robot's entry before its latest
        self._samples: dict[str, deque] = {}
        self._seq = 0
        self.version = 0  # bumped on every record; the event stream sends when it moves
        self.closed = False  # set on shutdown: every event stream ends at once
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()

    # -- the request path ------------------------------------------------------------------

    def record(self, obs: Any, chunk: Any, frames: dict | None, timing: dict[str, float]) -> None:
        """O(1): references and one sample. Never raises into the request."""
        now = time.monotonic()
        rid = obs.robot_id or "default"
        with self._lock:
            self._seq += 1
            prev = self._entries.get(rid)
            if prev is not None:
                # still served for a moment: a page may be loading its frames as the next request lands
                self._previous[rid] = prev
            self._entries[rid] = Entry(
                seq=self._seq, robot_id=rid, embodiment=obs.embodiment, instruction=obs.instruction,
                wall_time=time.time(), views=dict(obs.images), future=frames, actions=chunk.actions,
                execute_n=int(chunk.execute_n), dt=float(chunk.dt), chunk_id=chunk.chunk_id, model=chunk.model,
                timing=dict(timing), execution=_execution(obs))
            e = self._entries[rid]
            if frames is not None:
                e.future_chunk = chunk.chunk_id
            elif prev is not None and prev.future:
                e.future, e.future_chunk = prev.future, prev.future_chunk
            self._entries.move_to_end(rid)
            samples = self._samples.setdefault(rid, deque(maxlen=self.max_samples))
            samples.append((now, timing))
            self._prune(samples, now)
            while len(self._entries) > self.max_robots:
                old, _ = self._entries.popitem(last=False)
                self._samples.pop(old, None)
                self._previous.pop(old, None)
            self.version += 1
        self._wake()

    def attach_future(self, robot_id: str, chunk_id: str, frames: dict) -> None:
        """The predicted frames of a chunk, decoded after it was answered (they follow the chunk):
        they replace what the robot's latest entry shows unless it already has its own."""
        with self._lock:
            e = self._entries.get(robot_id)
            if e is None or e.future_chunk == e.chunk_id:
                return
            e.future, e.future_chunk = frames, chunk_id
            e.jpeg = {k: v for k, v in e.jpeg.items() if k[0] != "future"}  # thumbnails of the old frames
            self.version += 1
        self._wake()

    def close(self) -> None:
        """End every event stream (the server is stopping; a stream would otherwise hold it)."""
        self.closed = True
        self._wake()

    def _wake(self) -> None:
        with self._lock:
            waiters = list(self._waiters)
        for loop, ev in waiters:
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:  # that loop is closed: its stream is gone
                pass

    def _prune(self, samples: deque, now: float) -> None:
        while samples and now - samples[0][0] > self.window_s:
            samples.popleft()

    # -- readers (the console's thread or the event loop) ----------------------------------

    def robots(self) -> list[str]:
        with self._lock:
            return list(self._entries)

    def entry(self, robot_id: str) -> Entry | None:
        with self._lock:
            return self._entries.get(robot_id)

    def stats(self, robot_id: str) -> dict:
        """p50/p90 per stage over the last window (ms), and the sample count."""
        now = time.monotonic()
        with self._lock:
            samples = self._samples.get(robot_id)
            if not samples:
                return {"n": 0, "window_s": self.window_s, "stages": {}}
            self._prune(samples, now)
            rows = [stage_ms(t) for _, t in samples]
        out: dict[str, dict] = {}
        for key in (*TIMING_STAGES, "total"):
            xs = [r[key] for r in rows if key in r]
            if xs:
                out[key] = {**percentiles(xs), "n": len(xs)}
        return {"n": len(rows), "window_s": self.window_s, "stages": out}

    def snapshot(self, workers: dict | None = None) -> dict:
        robots = []
        for rid in reversed(self.robots()):  # most recently updated first
            e = self.entry(rid)
            if e is not None:
                robots.append(dict(e.summary(), stats=self.stats(rid)))
        return {"version": self.version, "server_time": time.time(), "robots": robots,
                "workers": workers or {}}

    def image(self, robot_id: str, seq: int, kind: str, view: str, index: int = 0) -> bytes | None:
        """A JPEG of entry `seq`'s view (kind 'view') or predicted frame (kind 'future'), or None
        when that entry has been replaced or has no such frame. Encoded once, then cached."""
        e = self.entry(robot_id)
        if e is not None and e.seq != seq:
            with self._lock:
                e = self._previous.get(robot_id)
        if e is None or e.seq != seq:
            return None
        key = (kind, view, index)
        cached = e.jpeg.get(key)
        if cached is not None:
            return cached
        if kind == "view" and view in e.views and index == 0:
            data = _jpeg(e.views[view])
        elif kind == "future" and e.future and view in e.future and 0 <= index < len(e.future[view]):
            data = _jpeg(e.future[view][index], THUMB_SIZE)
        else:
            return None
        e.jpeg[key] = data  # at most 3 views + 6 frames per view per entry
        return data

    # -- live updates ----------------------------------------------------------------------

    def subscribe(self) -> asyncio.Event:
        ev = asyncio.Event()
        with self._lock:
            self._waiters.add((asyncio.get_running_loop(), ev))
        return ev

    def unsubscribe(self, ev: asyncio.Event) -> None:
        with self._lock:
            self._waiters = {w for w in self._waiters if w[1] is not ev}

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._waiters)
