"""Gateway settings: one frozen dataclass injected into the app factory (nothing read at import)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Optional

from geact_proto import DEFAULT_MAX_BYTES, Stage
from geact_proto.zconfig import ZenohSettings

TOKEN_ENV = "GEACT_API_TOKEN"


@dataclass(frozen=True)
class StageTimeouts:
    """Seconds per stage hop. A dead worker answers at once (zero replies); a stalled one costs
    exactly its stage's timeout, so the client sees 503 within timeout + ~0 s."""

    grounding: float = 10.0
    encode: float = 10.0
    plan: float = 10.0
    idm: float = 10.0
    decode: float = 30.0  # off the action path; decoding 18 frames is the slowest hop

    def __post_init__(self) -> None:
        for s in Stage:
            v = getattr(self, s.value)
            if not (isinstance(v, (int, float)) and 0 < v <= 600):
                raise ValueError(f"StageTimeouts.{s.value}: expected seconds in (0, 600], got {v!r}")

    def of(self, stage: Stage | str) -> float:
        return float(getattr(self, Stage(stage).value))

    @classmethod
    def uniform(cls, seconds: float, decode: Optional[float] = None) -> "StageTimeouts":
        return cls(seconds, seconds, seconds, seconds, decode if decode is not None else max(seconds, 30.0))


@dataclass(frozen=True)
class GatewaySettings:
    zenoh: ZenohSettings = field(default_factory=lambda: ZenohSettings(listen=("tcp/127.0.0.1:7447",)))
    timeouts: StageTimeouts = field(default_factory=StageTimeouts)
    api_token: Optional[str] = None  # bearer token; None = open (loopback default)
    max_body_bytes: int = 32 * 1024 * 1024  # 3 raw views are 0.9 MB; 32 MB leaves room for PNGs
    max_observation_bytes: int = DEFAULT_MAX_BYTES // 8
    # Seconds from the request's headers to the end of its body before 408: a client that trickles
    # its body (slow-loris) is cut off instead of holding a connection and its buffers for ever.
    # 32 MiB over a 10 Mbit/s uplink takes ~27 s; a real robot sends ~1 MB.
    body_timeout_s: float = 30.0
    model_name: Optional[str] = None  # shown in /metadata until a worker reports its model
    publish_actions: bool = True  # also put each chunk on the robot's action key
    serve_observations: bool = True  # answer Zenoh-native observation puts
    zenoh_threads: int = 64  # blocking gets run here: 8 robots x 2 parallel hops, with headroom
    console_robots: int = 8  # GET /console keeps the latest request of this many robots; 0 = off
    console_window_s: float = 60.0  # ... and their stage timings over this window (p50/p90)
    futures_kept: int = 32  # predicted frames of this many recent chunks stay fetchable (~5 MB each)

    def __post_init__(self) -> None:
        if self.max_body_bytes < 1024:
            raise ValueError(f"GatewaySettings.max_body_bytes: expected >= 1024, got {self.max_body_bytes}")
        if not 0 < self.body_timeout_s <= 3600:
            raise ValueError(f"GatewaySettings.body_timeout_s: expected seconds in (0, 3600], "
                             f"got {self.body_timeout_s!r}")
        if self.console_robots < 0 or self.console_window_s <= 0:
            raise ValueError(f"GatewaySettings.console_robots/console_window_s: expected >= 0 / > 0, got "
                             f"{self.console_robots}/{self.console_window_s}")
        if self.futures_kept < 1:
            raise ValueError(f"GatewaySettings.futures_kept: expected >= 1, got {self.futures_kept}")
        if self.api_token is not None and not self.api_token.strip():
            raise ValueError("GatewaySettings.api_token: expected a non-empty token or None")

    @staticmethod
    def token_from_env() -> Optional[str]:
        tok = os.environ.get(TOKEN_ENV, "").strip()
        return tok or None
