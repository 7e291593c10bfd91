"""How the control loop switches from one chunk to the next (`--execution`), and the inference delay
it runs them under (`--delay-steps`).

  sync   ask when execute_n rows have run, hold still until the reply, run it from row 0
  async  ask then, keep executing the current chunk, switch to the reply when it arrives (naive)
  blend  as async, fading the old chunk into the new one linearly over blend_n steps (`--async`)
  rtc    as async, sending the execution state (geact_proto.ExecutionState: the rows not yet run and
         the delay d), so the server makes the reply continue them (real-time chunking, arXiv
         2506.07339): switched to at arrival, not blended

The delay: an integer D simulates it deterministically (the call runs with the sim paused, then the
robot executes D more steps of the old chunk, or holds still D steps in sync, before the reply
applies); `auto` does the same with each call's own measured latency, rounded up to control steps,
and sends rtc's d from the latencies of the calls before it; none (the default) is the real one:
the reply lands when it lands, the loop paced to the 30 Hz wall clock (sync pauses the sim).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from geact_proto import DENSE_ACTIONS, ActionChunk, ExecutionState

EXECUTIONS = ("sync", "async", "blend", "rtc")
Execution = Literal["sync", "async", "blend", "rtc"]
DelaySteps = int | Literal["auto"] | None
MAX_DELAY = DENSE_ACTIONS - 1
RECENT_CALLS = 3  # `auto`: d is the largest delay of this many recent calls (a late reply runs unguided rows)


def parse_delay(text: str | None) -> DelaySteps:
    """`--delay-steps` as typed: an integer 0..51, `auto`, or nothing."""
    if text is None or text.strip().lower() in ("", "none"):
        return None
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"--delay-steps: expected an integer in [0, {MAX_DELAY}] or 'auto', got {text!r}") from None
    check_delay(value)
    return value


def check_delay(value: DelaySteps) -> None:
    ok = value is None or value == "auto" or (isinstance(value, int) and not isinstance(value, bool)
                                              and 0 <= value <= MAX_DELAY)
    if not ok:
        raise ValueError(f"--delay-steps: expected an integer in [0, {MAX_DELAY}] or 'auto', got {value!r}")


def steps_of(latency_ms: float, dt: float) -> int:
    """Control steps a reply `latency_ms` late misses: latency / dt, rounded up."""
    return min(MAX_DELAY, max(0, math.ceil(latency_ms / 1e3 / dt - 1e-9)))


def expected_delay(delay: DelaySteps, latencies_ms: list[float], dt: float) -> int:
    """rtc's d for the next call: the given D, or (auto, real) the largest delay of the recent calls."""
    if isinstance(delay, int):
        return delay
    return max((steps_of(ms, dt) for ms in latencies_ms[-RECENT_CALLS:]), default=0)


def execution_state(chunk: ActionChunk, offset: int, delay: int, max_guidance: float,
                    jacobian: str = "vjp") -> ExecutionState | None:
    """What the robot tells the server of `chunk` when it observes at its row `offset`; None when no row is left."""
    remaining = np.asarray(chunk.actions[offset:], dtype=np.float32)
    if offset < 0 or remaining.shape[0] == 0:
        return None
    return ExecutionState(remaining_actions=remaining, delay_steps=min(delay, remaining.shape[0]),
                          max_guidance=max_guidance, prev_chunk_id=chunk.chunk_id, jacobian=jacobian)


@dataclass(frozen=True)
class ChunkSwitch:
    """Where a chunk took over (EpisodeResult.extra["chunks"], the Rerun recording's execution/*)."""

    observed: int  # env step of its observation: its row 0 was due then
    start: int  # env step at which it took over (its row `start - observed` ran first, or row 0 after a hold)
    delay: int  # steps between the two, run on the previous chunk or held still
    frozen: int  # rows the server was asked to freeze (rtc's d; 0 otherwise)
    execution: str

    def to_json(self) -> dict:
        return asdict(self)
