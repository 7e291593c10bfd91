"""Gateway settings: one frozen dataclass injected into the app factory (nothing read at import);
its fields are `geact gateway`'s command line (tyro, geact_server/tyro_cli.py)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Annotated

from tyro.conf import Suppress, arg

from geact_proto import DEFAULT_MAX_BYTES, Stage
from geact_proto.zconfig import DEFAULT_ENDPOINT, ZenohSettings, secured
from geact_proto.zsecurity import GATEWAY

from geact_server.tyro_cli import bounded, text_form
from services.zenoh_cli import zenoh_flags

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
    def uniform(cls, seconds: float, decode: float | None = None) -> StageTimeouts:
        return cls(seconds, seconds, seconds, seconds, decode if decode is not None else max(seconds, 30.0))


def _uniform(text: str) -> StageTimeouts:
    """--stage-timeout SECONDS: StageTimeouts.uniform(seconds)."""
    seconds = float(text)
    if not seconds >= 0.1:
        raise ValueError(f"expected seconds >= 0.1, got {text}")
    return StageTimeouts.uniform(seconds)


def _uniform_seconds(t: StageTimeouts) -> str:
    """--stage-timeout's value: the one timeout of StageTimeouts.uniform(seconds)."""
    if t != StageTimeouts.uniform(t.grounding):
        raise ValueError(f"--stage-timeout gives every stage one timeout (StageTimeouts.uniform), not {t}")
    return str(t.grounding)


MIB = 1024 * 1024


def _mib_to_bytes(text: str) -> int:
    return round(float(text) * MIB)


def _bytes_to_mib(n: int) -> str:
    return str(n / MIB)


GATEWAY_ZENOH = zenoh_flags(ZenohSettings(listen=(DEFAULT_ENDPOINT,)),
                            listen="Zenoh endpoint(s) to listen on, comma-separated", listen_flag="zenoh-listen",
                            connect="Zenoh endpoint(s) to connect to, comma-separated, e.g. a router")


@dataclass(frozen=True)
class GatewaySettings:
    """`geact gateway`'s command line is these fields (tyro, geact_server/tyro_cli.py: type, default,
    docstring; `zenoh` flattened into --zenoh-listen/--connect/--mode). create_app uses all but the
    last group, which `geact gateway` uses to run it (services/cli.py)."""

    zenoh: Annotated[ZenohSettings, arg(constructor=GATEWAY_ZENOH)] = field(default_factory=GATEWAY_ZENOH)
    """where the gateway's Zenoh session listens (the workers connect to it)"""
    secure: Annotated[str | None, arg(metavar="DIR")] = None
    """security profile folder (`geact certs DIR`): TLS links, the gateway's certificate or password,
    access control on its listener and no fallback to an open bus (docs/serving.md, "The secured bus")"""
    timeouts: Annotated[StageTimeouts, text_form(_uniform, _uniform_seconds, metavar="SECONDS"),
                        arg(name="stage-timeout")] = field(default_factory=StageTimeouts)
    """seconds per stage hop before 503 (decode: at least 30)"""
    api_token: Annotated[str | None, Suppress] = None  # None = open (loopback)
    """No flag: a secret (a flag shows in ps and in the launcher's state file): `geact gateway` reads
    GEACT_API_TOKEN (TOKEN_ENV)."""
    # 3 raw views are 0.9 MB; 32 MB leaves room for PNGs
    max_body_bytes: Annotated[int, text_form(_mib_to_bytes, _bytes_to_mib, metavar="MIB"),
                              arg(name="max-body-mb")] = 32 * MIB
    """request body cap in MiB (413 above)"""
    max_observation_bytes: Annotated[int, Suppress] = DEFAULT_MAX_BYTES // 8
    """No flag: a Zenoh-native observation's cap, set in code from geact_proto's message cap; not a
    deployment choice so far."""
    # Seconds from the request's headers to the end of its body before 408: a client that trickles
    # its body (slow-loris) is cut off instead of holding a connection and its buffers for ever.
    # 32 MiB over a 10 Mbit/s uplink takes ~27 s; a real robot sends ~1 MB.
    body_timeout_s: Annotated[float, bounded(float, lo=0.1, hi=3600), arg(name="body-timeout")] = 30.0
    """seconds a client may take to send its body (408 after; stops slow-loris uploads)"""
    model_name: str | None = None  # shown in /metadata
    """model name until a worker reports one"""
    # /healthz and /readyz say it: `geact serve` sets a fresh one per launch, so it never takes another
    # server that answers its port for its own gateway (services/launcher.py).
    instance_id: str | None = None
    """an id /healthz and /readyz report (geact serve sets one per launch)"""
    publish_actions: Annotated[bool, Suppress] = True
    """No flag: for an app built in-process (create_app); a served gateway always puts each chunk on the
    robot's action key."""
    serve_observations: Annotated[bool, Suppress] = True
    """No flag: for an app built in-process (create_app); a served gateway always answers Zenoh-native
    observation puts."""
    zenoh_threads: Annotated[int, Suppress] = 64
    """No flag: sized in code: blocking gets run here, 8 robots x 2 parallel hops with headroom."""
    console_robots: Annotated[int, bounded(int, lo=0)] = 8
    """GET /console shows the latest request of this many robots; 0 turns the console off"""
    console_window_s: Annotated[float, Suppress] = 60.0
    """No flag: the console's p50/p90 window, a display choice set in code."""
    futures_kept: Annotated[int, Suppress] = 32
    """No flag: predicted frames of this many recent chunks stay fetchable (~5 MB each): bounded memory,
    set in code."""
    # How `geact gateway` serves the app (not read by create_app).
    http_host: str = "127.0.0.1"
    """HTTP bind address (loopback by default)"""
    http_port: int = 8000
    """HTTP port"""
    openpi_port: Annotated[int | None, bounded(int, lo=0, hi=65535, optional=True)] = None
    """also serve openpi clients (websocket, on --http-host) on this port; off unless given"""
    drain_timeout_s: Annotated[float, bounded(float, lo=0.0), arg(name="drain-timeout", help=(
        "on SIGTERM: seconds to finish the requests in flight (new ones get 503) before answering the rest with "
        "503"))] = 2.0
    log_level: str = "info"
    """logging level: debug, info, warning, error"""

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
        if self.secure is not None:
            self.bus()  # a bad profile fails here, at start, naming its file (never an open bus)

    def bus(self) -> ZenohSettings:
        """The session settings: `zenoh`, on the secured bus as the gateway with --secure."""
        return secured(self.zenoh, self.secure, GATEWAY)

    @staticmethod
    def token_from_env() -> str | None:
        tok = os.environ.get(TOKEN_ENV, "").strip()
        return tok or None
