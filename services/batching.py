"""Dynamic batching: concurrent requests for the same stage (and batch key) share one model call.

Requests that arrive while the model is busy are taken together on the next call without any
wait; `max_wait_ms` additionally holds a lone request briefly so that near-simultaneous robots
meet in one batch. 0 disables the hold (lowest single-robot latency).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Annotated, Any

from geact_server.tyro_cli import bounded


@dataclass(frozen=True)
class BatchSettings:
    """Dynamic batching: requests for the same stage share one model call."""

    max_batch: Annotated[int, bounded(int, lo=1)] = 8
    """dynamic batching: most requests per model call"""
    max_wait_ms: Annotated[float, bounded(float, lo=0, hi=1000)] = 1.0
    """dynamic batching: hold a lone request this long (0: no hold)"""

    def __post_init__(self) -> None:
        if not isinstance(self.max_batch, int) or self.max_batch < 1:
            raise ValueError(f"BatchSettings.max_batch: expected an int >= 1, got {self.max_batch!r}")
        if not 0 <= self.max_wait_ms <= 1000:
            raise ValueError(f"BatchSettings.max_wait_ms: expected 0..1000, got {self.max_wait_ms!r}")


@dataclass
class Pending:
    stage: Any  # geact_proto.Stage
    key: Hashable  # requests batch together only with equal (stage, key)
    request: Any
    query: Any  # the zenoh.Query to answer
    t_recv: float = field(default_factory=time.perf_counter)
    # A put with a supersede key replaces the queued requests of the same stage and key (a robot's
    # older decode); None: it replaces nothing
    supersede: Hashable | None = None

    @property
    def group(self) -> tuple[Any, Hashable]:
        return (self.stage, self.key)


class Batcher:
    def __init__(self, settings: BatchSettings):
        self.settings = settings
        self._items: deque[Pending] = deque()
        self._cv = threading.Condition()
        self._closed = False

    def put(self, item: Pending) -> list[Pending]:
        """Queue `item`; -> the queued requests it supersedes (same stage and supersede key, not yet
        taken by a batch), removed from the queue for the caller to answer."""
        with self._cv:
            gone: list[Pending] = []
            if item.supersede is not None:
                keep: deque[Pending] = deque()
                for old in self._items:
                    (gone if old.stage == item.stage and old.supersede == item.supersede else keep).append(old)
                self._items = keep
            self._items.append(item)
            self._cv.notify_all()
            return gone

    def __len__(self) -> int:
        with self._cv:
            return len(self._items)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """No more puts; next_batch drains what is queued, then returns None."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def _take_group(self, group: tuple[Any, Hashable], batch: list[Pending]) -> None:
        keep: deque[Pending] = deque()
        while self._items:
            item = self._items.popleft()
            if item.group == group and len(batch) < self.settings.max_batch:
                batch.append(item)
            else:
                keep.append(item)
        self._items = keep

    def next_batch(self) -> list[Pending] | None:
        """Oldest request first (FIFO fairness across stages), plus its compatible followers."""
        with self._cv:
            while not self._items:
                if self._closed:
                    return None
                self._cv.wait()
            first = self._items.popleft()
            batch = [first]
            self._take_group(first.group, batch)
            deadline = time.perf_counter() + self.settings.max_wait_ms / 1e3
            while len(batch) < self.settings.max_batch and not self._closed:
                left = deadline - time.perf_counter()
                if left <= 0:
                    break
                self._cv.wait(left)
                self._take_group(first.group, batch)
            return batch
