"""What a robot that runs chunks asynchronously tells the server about the chunk it is executing,
so the next one continues it: real-time chunking (RTC; Black, Galliker, Levine 2025, arXiv
2506.07339, "Real-Time Execution of Action Chunking Flow Policies").

While the server computes the next chunk the robot keeps executing the current one, so the new
chunk's first `delay_steps` rows (the paper's inference delay d) will never run: the server
freezes them to the robot's, guides the rest of the overlap softly toward it (weights decaying
as eq. 5) and leaves the tail free (geact_server/objectives/rtc.py). Row i of `remaining_actions`
is due at the same control step as row i of the chunk asked for: row 0 at the step the observation
was taken. An Observation without it is served as before.
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import model_validator

from geact_proto.constants import DENSE_ACTIONS
from geact_proto.errors import ValidationFailure
from geact_proto.schemas._arrays import describe, require_positive_finite
from geact_proto.schemas._base import WireModel
from geact_proto.schemas._types import ChunkActions, ChunkId, checked

DEFAULT_MAX_GUIDANCE = 5.0  # the paper's beta (its experiments' value)
# beta clips only the first Euler step's weight (eq. for the guidance weight: infinite at noise); past
# steps/1 = 5 that step overshoots the prefix, and a weight of 1e30 would overflow: hold it to the paper's
# range with room to spare.
MAX_GUIDANCE = 100.0
MAX_DELAY = DENSE_ACTIONS - 1  # at least the chunk's last row is new
# How the guidance term reaches the noised chunk: "vjp" through the flow's estimate of the final chunk
# (Algorithm 1: g = e . d a_hat / d a_t, a backward pass per step), "identity" with that Jacobian taken
# as the identity (g = e: no backward pass). A flow that depends weakly on its noised input (an IDM that
# sees the future) has a small Jacobian, so "vjp" pulls the prefix and "identity" pins it
# (docs/serving.md, "Real-time chunking", measured).
JACOBIANS = ("vjp", "identity")


def _int_in(v: Any, field: str, *, lo: int, hi: int) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or not lo <= int(v) <= hi:
        raise ValidationFailure(field, f"an integer in [{lo}, {hi}]", describe(v))
    return int(v)


def _max_guidance(v: Any, field: str) -> float:
    x = require_positive_finite(v, field, allow_zero=True)
    if x > MAX_GUIDANCE:
        raise ValidationFailure(field, f"a finite number in [0, {MAX_GUIDANCE:g}]", describe(v))
    return x


def _jacobian(v: Any, field: str) -> str:
    if not isinstance(v, str) or v not in JACOBIANS:
        raise ValidationFailure(field, f"one of {list(JACOBIANS)}", describe(v))
    return v


def _horizon(v: Any, field: str) -> int | None:
    return None if v is None else _int_in(v, field, lo=1, hi=DENSE_ACTIONS)


class ExecutionState(WireModel):
    """The robot's chunk in flight; its fields are checked together (delay and horizon against the
    remaining rows). The embodiment's dof is checked by the message that carries it."""

    # float32 [n, dof], 1 <= n <= 52: the previous chunk's rows not yet executed when the
    # observation was taken (absolute joint targets, as every chunk's)
    remaining_actions: ChunkActions
    # d: how many of them will run before this request's chunk applies (the client's latency estimate,
    # in control steps); frozen, i.e. guided with weight 1
    delay_steps: Annotated[int, checked(_int_in, lo=0, hi=MAX_DELAY)]
    # beta: the guidance weight's clip; 0 samples as without an execution state
    max_guidance: Annotated[float, checked(_max_guidance)] = DEFAULT_MAX_GUIDANCE
    # s: the mask is 0 from row H - s on (H = 52); None: H - n, every remaining row guided
    execution_horizon: Annotated[int | None, checked(_horizon)] = None
    prev_chunk_id: ChunkId | None = None  # the chunk being executed (logs, the console)
    # the guidance's Jacobian (JACOBIANS above): "vjp" is the paper's, "identity" needs no backward pass
    jacobian: Annotated[str, checked(_jacobian)] = "vjp"

    @model_validator(mode="after")
    def _consistent(self) -> ExecutionState:
        n = self.remaining_actions.shape[0]
        if not 1 <= n <= DENSE_ACTIONS:
            raise ValidationFailure("remaining_actions", f"float array of shape (n, dof) with 1 <= n <= "
                                    f"{DENSE_ACTIONS} (the rows of a chunk not yet executed)",
                                    describe(self.remaining_actions))
        if self.delay_steps > n:
            raise ValidationFailure("delay_steps", f"an integer in [0, {n}] (at most the {n} remaining actions)",
                                    self.delay_steps)
        lo, hi = DENSE_ACTIONS - n, DENSE_ACTIONS - self.delay_steps
        if self.execution_horizon is not None and not lo <= self.execution_horizon <= hi:
            # H - s must lie in [d, n]: the soft region starts after the frozen rows and ends with the rows sent
            raise ValidationFailure("execution_horizon", f"an integer in [{lo}, {hi}] (the guided rows, "
                                    f"{DENSE_ACTIONS} - s, between delay_steps {self.delay_steps} and the {n} "
                                    "remaining actions)", self.execution_horizon)
        return self

    @property
    def guided_rows(self) -> int:
        """H - s: rows 0 .. H-s-1 of the new chunk are guided toward `remaining_actions`, the rest are free."""
        n = self.remaining_actions.shape[0]
        return n if self.execution_horizon is None else DENSE_ACTIONS - self.execution_horizon


def check_execution(v: Any, field: str = "execution") -> ExecutionState | None:
    """An ExecutionState, a map of its fields (msgpack, JSON, openpi) or None; a failure names the
    field under `field` ("execution.delay_steps")."""
    if v is None or isinstance(v, ExecutionState):
        return v
    if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
        raise ValidationFailure(field, "a map of the ExecutionState fields (remaining_actions, delay_steps, ...)",
                                describe(v))
    try:
        return ExecutionState(**v)
    except ValidationFailure as e:
        env = e.envelope
        raise ValidationFailure(f"{field}.{env.field}", env.expected or "", env.received, code=env.code) from None


def check_execution_dof(execution: ExecutionState | None, dof: int, embodiment: str,
                        field: str = "execution") -> None:
    if execution is not None and execution.remaining_actions.shape[1] != dof:
        raise ValidationFailure(f"{field}.remaining_actions", f"float array of shape (n, {dof}) for {embodiment}",
                                describe(execution.remaining_actions))


Execution = Annotated[ExecutionState | None, checked(check_execution)]
