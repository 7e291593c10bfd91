"""The control loop: render, ask, validate, execute the first execute_n actions at 30 Hz, re-plan.

How a reply takes over from the chunk being executed is `LoopConfig.execution`
(robot_client/control/execution.py): sync waits for each chunk (the sim pauses, as a robot would
hold still); async, blend and rtc ask for the next chunk when execute_n (minus `prefetch`) actions
have run and keep executing the current chunk's later rows while the reply is in flight, then
switch to it (async), blend the overlap linearly over `blend_n` steps so the commanded joints never
jump (blend, `--async`: LeRobot async inference does the same, minus pickle), or switch to a reply
the server made continuous with the rows it was told were still to run (rtc, real-time chunking).
A reply's row 0 is due at the step its observation was taken, so the rows already overtaken are
skipped. `delay_steps` simulates the inference delay deterministically (or measures it: `auto`);
without it the delay is the real one, paced to the 30 Hz wall clock.

Robustness: this loop is the retry layer for a slow or failing server (the HTTP client retries
only connection establishment, docs/serving.md "Retries and timeouts"): after a failed call the
arm holds its last commanded position for `hold_steps` and the loop asks again with a fresh
observation, up to `max_failures` in a row; a chunk that fails validation
(ActionChunk.validate_for, non-finite values) is never applied.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from tyro.conf import Suppress, arg

from geact_proto import (
    DEFAULT_MAX_GUIDANCE,
    DENSE_ACTIONS,
    IMAGE_SIZE,
    JACOBIANS,
    ActionChunk,
    ExecutionState,
    Observation,
    ProtocolError,
    ValidationFailure,
)

from robot_client.control.execution import (
    EXECUTIONS,
    ChunkSwitch,
    DelaySteps,
    Execution,
    check_delay,
    execution_state,
    expected_delay,
    steps_of,
)
from robot_client.control.metrics import EpisodeResult
from robot_client.control.policy import ControlPolicy, PolicyGaveUp
from robot_client.sim.env import VIEWS, SimEnv
from robot_client.sim.robot import EMBODIMENT
from robot_client.sim.scene import CONTROL_DT
from robot_client.tasks import checks
from robot_client.tasks.base import Episode, Goal

log = logging.getLogger("robot_client")

# Called after every executed step; returning an instruction switches to it (stress tests).
StepHook = Callable[[SimEnv, str], str | None]


# No flag (`robot_client eval`'s command line nests this class, tyro): tuned in code, one setting for
# every evaluation so that their numbers compare.
TUNED = Suppress


@dataclass(frozen=True)
class LoopConfig:
    """The control loop: when to ask for a chunk, how much of it to execute, how the next takes over."""

    execution: Execution = "sync"
    """sync (hold still for each chunk) | async (switch at arrival) | blend (fade the overlap) | rtc (real-time
    chunking: send the rows still to run, the server continues them; switch at arrival)"""
    delay_steps: Annotated[DelaySteps, arg(metavar="D|auto")] = None
    """simulated inference delay in control steps: the old chunk runs D more steps (sync: the arm holds still)
    before the reply applies; auto: each call's own latency / dt, rounded up (rtc's d from the calls before); unset:
    the real delay, paced to the wall clock"""
    max_guidance: float = DEFAULT_MAX_GUIDANCE
    """rtc: the guidance weight's clip beta (0: the plain sampler)"""
    # identity by default: on the shipped model it pins the frozen rows where the paper's vjp only pulls
    # them (docs/serving.md, "Real-time chunking": the largest switch step at D = 6, 0.015 against 0.071 rad)
    rtc_jacobian: str = "identity"
    """rtc: the guidance's Jacobian, identity (no backward pass) or vjp (the paper's Algorithm 1)"""
    async_mode: Annotated[bool, arg(name="async")] = False
    """the same as --execution blend (kept for older command lines)"""
    execute_n: int | None = None  # None: the chunk's own execute_n (30 for GE-Act)
    """override the chunk's execute_n"""
    # async modes: ask this many steps before execute_n run out. 0 keeps sync's cadence (one call per
    # execute_n steps) while rows execute_n..51 of the current chunk cover up to 730 ms of latency.
    prefetch: Annotated[int, TUNED] = 0
    blend_n: Annotated[int, TUNED] = 8  # blend: steps over which the old chunk fades into the new one
    hold_steps: Annotated[int, TUNED] = 6  # steps the arm holds position after a failed call before asking again
    max_failures: Annotated[int, TUNED] = 5  # consecutive failed calls before the episode is abandoned
    robot_id: Annotated[str, TUNED] = "sim"
    # Pace steps to the 30 Hz wall clock. None: only where the delay is the real one (an async mode
    # without delay_steps), where the reply must race real time; a synchronous or simulated-delay sim
    # simply pauses while the robot would hold still or the server thinks.
    realtime: Annotated[bool | None, TUNED] = None

    @property
    def overlapped(self) -> bool:
        """The robot keeps executing while the next chunk is computed (every mode but sync)."""
        return self.execution != "sync"

    @property
    def simulated(self) -> bool:
        """The delay is simulated (D or auto), not the wall clock's."""
        return self.delay_steps is not None

    @property
    def paced(self) -> bool:
        return (self.overlapped and not self.simulated) if self.realtime is None else self.realtime

    def __post_init__(self) -> None:
        if self.execution not in EXECUTIONS:
            raise ValueError(f"execution: expected one of {'|'.join(EXECUTIONS)}, got {self.execution!r}")
        if self.async_mode:
            if self.execution not in ("sync", "blend"):
                raise ValueError(f"--async is --execution blend: expected no other --execution, got {self.execution!r}")
            object.__setattr__(self, "execution", "blend")
            object.__setattr__(self, "async_mode", False)  # one name for the mode from here on
        check_delay(self.delay_steps)
        if not 0 <= self.max_guidance <= 100:
            raise ValueError(f"max_guidance: expected a number in [0, 100], got {self.max_guidance}")
        if self.rtc_jacobian not in JACOBIANS:
            raise ValueError(f"rtc_jacobian: expected one of {'|'.join(JACOBIANS)}, got {self.rtc_jacobian!r}")
        if self.execute_n is not None and not 1 <= self.execute_n <= DENSE_ACTIONS:
            raise ValueError(f"execute_n: expected 1..{DENSE_ACTIONS}, got {self.execute_n}")
        if not 0 <= self.prefetch < DENSE_ACTIONS or not 0 <= self.blend_n < DENSE_ACTIONS:
            raise ValueError(f"prefetch/blend_n: expected 0..{DENSE_ACTIONS - 1}, got {self.prefetch}/{self.blend_n}")


def _black() -> dict[str, np.ndarray]:
    return {v: np.zeros((*IMAGE_SIZE, 3), np.uint8) for v in VIEWS}


def observe(env: SimEnv, instruction: str, robot_id: str, images: dict | None = None,
            execution: ExecutionState | None = None) -> Observation:
    if images is None:
        if env.can_render:
            images = env.render()
        else:
            # Headless evaluation of the scripted expert (it reads the sim, not pixels).
            images = _black()
    return Observation(embodiment=EMBODIMENT, instruction=instruction, images=images, state=env.state(),
                       robot_id=robot_id, execution=execution)


def check_chunk(chunk: ActionChunk) -> ActionChunk:
    """The last gate before the motors: exact shape for this robot and finite numbers."""
    chunk.validate_for(EMBODIMENT)
    if not (np.isfinite(chunk.actions).all() and np.isfinite(chunk.sparse_actions).all()):
        raise ValidationFailure("actions", "finite joint targets", "NaN or inf values")
    return chunk


@dataclass
class _Pending:
    """A call in flight: its reply (or the future of it), the step of its observation, the step the
    reply applies at (a simulated delay; None: when the future is done) and the rows it asked to freeze."""

    reply: Future | ActionChunk | None
    observed: int
    due: int | None
    frozen: int = 0

    def ready(self, step: int) -> bool:
        if self.due is not None:
            return step >= self.due
        return not isinstance(self.reply, Future) or self.reply.done()

    def result(self) -> ActionChunk | None:
        return self.reply.result() if isinstance(self.reply, Future) else self.reply

    def wait(self, step: int) -> int:
        """Steps until the reply is due (0 for the real delay: it has been waited for)."""
        return 0 if self.due is None else max(0, self.due - step)

    def switch(self, step: int, execution: str) -> ChunkSwitch:
        return ChunkSwitch(observed=self.observed, start=step, delay=step - self.observed, frozen=self.frozen,
                           execution=execution)


class SimLoop:
    def __init__(self, env: SimEnv, policy: ControlPolicy, resolve: Callable[[str], Goal],
                 config: LoopConfig = LoopConfig(), *, video=None, hook: StepHook | None = None, recorder=None):
        """`recorder`: a RerunRecorder (or anything with its hooks), called from this thread only."""
        self.env, self.policy, self.resolve, self.cfg = env, policy, resolve, config
        self.video, self.hook, self.recorder = video, hook, recorder
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="policy") if policy.remote else None
        self._tick: float | None = None

    # ------------------------------------------------------------------ one call
    def _call(self, obs: Observation, res: EpisodeResult) -> ActionChunk | None:
        t = time.perf_counter()
        try:
            chunk = self.policy.act(obs)
        except ValidationFailure as e:  # the reply was not a valid chunk at all
            res.rejected_chunks += 1
            self._note(res, f"rejected reply: {e}")
            return None
        except ProtocolError as e:  # server down/slow, or a typed error from the gateway
            res.failed_calls += 1
            self._note(res, f"policy call failed: {e}")
            return None
        except PolicyGaveUp as e:
            res.error = str(e)
            return None
        res.calls += 1
        res.latencies_ms.append((time.perf_counter() - t) * 1e3)
        try:
            return check_chunk(chunk)
        except ValidationFailure as e:
            res.rejected_chunks += 1
            self._note(res, f"chunk not applied: {e}")
            return None

    def _note(self, res: EpisodeResult, msg: str) -> None:
        notes = res.extra.setdefault("messages", [])
        if msg not in notes and len(notes) < 10:
            notes.append(msg)
            log.warning(msg)

    # ------------------------------------------------------------------ stepping
    def _step(self, action: np.ndarray, instruction: str, chunk: ActionChunk | None, offset: int) -> str | None:
        if self.cfg.paced:
            now = time.perf_counter()
            if self._tick is None or now - self._tick > 1.0:  # first step, or after a long stall
                self._tick = now
            time.sleep(max(0.0, self._tick - now))
            self._tick += CONTROL_DT
        self.env.step(action)
        if self.video is not None or self.recorder is not None:
            images = self.env.render() if self.env.can_render else None  # once, for both
            if self.video is not None:
                self.video.write(images, self._predicted(chunk), offset)
            if self.recorder is not None:
                self.recorder.on_step(self.env.steps, images, self.env.state(), action)
        return self.hook(self.env, instruction) if self.hook else None

    def _predicted(self, chunk: ActionChunk | None):
        """The chunk's predicted frames: in the chunk (an in-process policy), or the remote
        policy's fetch of them, which the video writer waits for without stalling this loop."""
        if chunk is None:
            return None
        if chunk.future_frames is not None:
            return chunk.future_frames
        fetch = getattr(self.policy, "futures", None)
        return fetch(chunk) if fetch is not None else None

    def _adopted(self, chunk: ActionChunk, step0: int, res: EpisodeResult, switch: ChunkSwitch) -> None:
        res.extra.setdefault("chunks", []).append(switch.to_json())
        if self.recorder is not None:
            self.recorder.on_chunk(step0, chunk, res.latencies_ms[-1] if res.latencies_ms else None,
                                   frames=self._predicted(chunk), switch=switch)

    def _done(self, instruction: str) -> bool:
        return checks.success(self.resolve(instruction), self.env)

    def _request(self, obs: Observation, res: EpisodeResult) -> _Pending:
        """Send one observation: in the policy thread (the real delay), or now with the sim paused
        and the reply due `delay_steps` (or, auto, its own latency in steps) later."""
        cfg, step = self.cfg, self.env.steps
        frozen = obs.execution.delay_steps if obs.execution is not None else 0
        if not cfg.simulated:
            reply = self._pool.submit(self._call, obs, res) if self._pool is not None else self._call(obs, res)
            return _Pending(reply, step, None, frozen)
        calls = res.calls
        reply = self._call(obs, res)
        if isinstance(cfg.delay_steps, int):
            delay = cfg.delay_steps
        else:  # auto: what this call's latency would have cost a robot
            delay = steps_of(res.latencies_ms[-1], CONTROL_DT) if res.calls > calls else 0
        return _Pending(reply, step, step + delay, frozen)

    def run(self, episode: Episode, max_steps: int | None = None) -> EpisodeResult:
        env, cfg = self.env, self.cfg
        max_steps = max_steps or episode.max_steps
        instruction = episode.instruction
        res = EpisodeResult(episode.task, episode.seed, instruction, False, False, 0)
        failures = 0
        chunk: ActionChunk | None = None
        step0 = 0  # env step at which chunk row 0 is due
        pending: _Pending | None = None
        blend: tuple[ActionChunk, int, int] | None = None  # (old chunk, its step0, blend start step)
        if self.recorder is not None:
            self.recorder.begin_episode(episode.task, episode.seed, instruction)

        def hold(steps: int) -> str | None:
            new = None
            for _ in range(steps):
                if env.steps >= max_steps:
                    break
                new = self._step(env.last_action, instruction, None, 0) or new
            return new

        while env.steps < max_steps and not res.error and not self._done(instruction):
            if chunk is None:  # first call, after a failure, or after an instruction switch: nothing to execute
                p = self._request(observe(env, instruction, cfg.robot_id), res)
                got = p.result()
                if res.error:
                    break
                if got is None:
                    failures += 1
                    if failures >= cfg.max_failures:
                        res.error = f"{failures} failed policy calls in a row; last: {res.extra['messages'][-1]}"
                        break
                    switched = hold(max(cfg.hold_steps, p.wait(env.steps)))
                    if switched:
                        instruction = switched
                    continue
                switched = hold(p.wait(env.steps))  # a simulated delay: the arm stands still meanwhile
                if switched and switched != instruction:
                    instruction = switched
                    continue
                failures, chunk, step0, pending, blend = 0, got, env.steps, None, None
                self._adopted(chunk, step0, res, p.switch(env.steps, cfg.execution))
            n = cfg.execute_n or chunk.execute_n
            offset = env.steps - step0
            if cfg.overlapped:
                if pending is None and offset >= n - cfg.prefetch:
                    ex = None
                    if cfg.execution == "rtc":  # the rows still to run, d of them before the reply applies
                        ex = execution_state(chunk, offset, expected_delay(cfg.delay_steps, res.latencies_ms,
                                                                            CONTROL_DT), cfg.max_guidance,
                                             cfg.rtc_jacobian)
                    pending = self._request(observe(env, instruction, cfg.robot_id, execution=ex), res)
                if pending is not None:
                    if pending.ready(env.steps):
                        p, pending = pending, None
                        got = p.result()
                        if got is not None and env.steps - p.observed < DENSE_ACTIONS:
                            if cfg.execution == "blend":
                                blend = (chunk, step0, env.steps)
                            chunk, step0 = got, p.observed
                            self._adopted(chunk, step0, res, p.switch(env.steps, cfg.execution))
                            offset = env.steps - step0
                    elif offset >= DENSE_ACTIONS:
                        if pending.due is None:
                            pending.result()  # everything predicted has been executed: wait for the reply
                            continue
                        action = env.last_action  # simulated: nothing left before the reply is due, hold still
                        switched = self._step(action, instruction, None, 0)
                        if switched and switched != instruction:
                            instruction, chunk, pending, blend = switched, None, None, None
                        continue
                if offset >= DENSE_ACTIONS:
                    chunk = None  # the reply failed and the chunk is used up: ask synchronously
                    continue
                action = chunk.actions[offset]
                if blend is not None:
                    old, old0, b0 = blend
                    k, j = env.steps - b0, env.steps - old0
                    if k < cfg.blend_n and j < DENSE_ACTIONS:
                        w = (k + 1) / (cfg.blend_n + 1)
                        action = (1 - w) * old.actions[j] + w * action
                    else:
                        blend = None
            else:
                if offset >= n:
                    chunk = None
                    continue
                action = chunk.actions[offset]
            switched = self._step(action, instruction, chunk, offset)
            if switched and switched != instruction:
                if self.recorder is not None:
                    self.recorder.note(env.steps, f"instruction switched to {switched!r}", "INFO")
                instruction, chunk, pending, blend = switched, None, None, None
        res.instruction = instruction
        goal = self.resolve(instruction)
        res.success, res.follow, res.steps = bool(checks.success(goal, env)), bool(checks.follow(goal, env)), env.steps
        if res.error is None and not res.success and env.steps >= max_steps:
            res.extra["timeout"] = True
        if self.recorder is not None:
            self.recorder.end_episode(res)
        return res

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        if hasattr(self.policy, "close"):
            self.policy.close()
