"""A worker's settings, WorkerSettings, whose fields are `geact worker`'s command line (tyro,
geact_server/tyro_cli.py), and the help texts `geact serve` shares for the flags it passes on."""

from __future__ import annotations

import os
import socket
import uuid
from dataclasses import dataclass, field
from typing import Annotated

from tyro.conf import Positional, Suppress, arg

from geact_proto import DEFAULT_MAX_BYTES, WORKER_KINDS, WORKER_STAGES, Stage
from geact_proto.zconfig import DEFAULT_ENDPOINT, ZenohSettings, secured
from geact_proto.zsecurity import worker_role

from geact_server.tyro_cli import FromEnv, bounded, one_of
from services.batching import BatchSettings
from services.zenoh_cli import zenoh_flags

# geact_server/runtime.py's registry, for the --runtime help of `geact worker` and `geact serve`
RUNTIME_HELP = ("eager, default (IDM K/V cache, grounding cache), compiled (torch.compile; ~1-2 min to start), "
                "compiled-cpp (and C++ graph wrappers: the fastest); geact_server/runtime.py")
# --dtype: Policy.autocast_dtype by name (torch is imported only when a worker loads its model)
AUTOCAST_DTYPES = {"fp32": None, "bf16": "bfloat16", "fp16": "float16"}
CHECKPOINT_HELP = "checkpoint directory, or a training run's folder (its latest checkpoint)"
SHIPPED = "(default: the shipped checkpoints/sim, when --preset is not given either)"
DTYPE_HELP = ("autocast dtype of the encode, plan, IDM and decode stages (the frozen VLM runs as loaded; "
              "CPUs without AMX/AVX512-BF16 emulate bf16, far slower: `geact bench --dtype`)")


# --connect/--listen/--mode: the flags of a nested ZenohSettings (services/zenoh_cli.py), defaults these
WORKER_ZENOH = zenoh_flags(ZenohSettings(connect=(DEFAULT_ENDPOINT,)),
                           listen="Zenoh endpoint(s) to listen on, comma-separated (usually none)",
                           connect="Zenoh endpoint(s) to connect to, comma-separated")


@dataclass(frozen=True)
class WorkerSettings:
    """`geact worker`'s command line is these fields (tyro, geact_server/tyro_cli.py: type, default,
    docstring; `zenoh` and `batch` flattened into --connect/--listen/--mode and --max-batch/--max-wait-ms).
    Neither preset nor checkpoint: the shipped checkpoint, which `geact worker` resolves (services/cli.py)."""

    kind: Annotated[str, Positional, one_of(WORKER_KINDS)]
    """worker kind"""
    zenoh: Annotated[ZenohSettings, arg(constructor=WORKER_ZENOH)] = field(default_factory=WORKER_ZENOH)
    """where this worker's Zenoh session connects"""
    secure: Annotated[str | None, arg(metavar="DIR")] = None
    """security profile folder (`geact certs DIR`): TLS links, this worker's certificate or password, and
    no fallback to an open bus (docs/serving.md, "The secured bus")"""
    preset: str | None = None
    """preset with RANDOM weights (debug, small, sim, paper)"""
    checkpoint: Annotated[str | None, arg(metavar="DIR", help=CHECKPOINT_HELP, help_behavior_hint=SHIPPED)] = None
    seed: int = 0
    """weight seed for --preset"""
    worker_id: Annotated[str | None, arg(help_behavior_hint="(default: kind-host-pid-random)")] = None
    """id in liveliness/replica keys"""
    batch: BatchSettings = field(default_factory=BatchSettings)
    """this worker's dynamic batching"""
    # 2-core dev machines are shared: do not let each worker take them all
    torch_threads: Annotated[int, bounded(int, lo=1), FromEnv("GEACT_TORCH_THREADS"),
                             arg(help_behavior_hint="(default: $GEACT_TORCH_THREADS, else 1)")] = 1
    """torch threads of this worker"""
    device: str = "cpu"
    """torch device, e.g. cuda:0"""
    runtime: Annotated[str, arg(help=f"how the model runs: {RUNTIME_HELP}")] = "default"
    dtype: Annotated[str, one_of(AUTOCAST_DTYPES), arg(help=DTYPE_HELP)] = "fp32"
    max_request_bytes: Annotated[int, Suppress] = DEFAULT_MAX_BYTES
    """No flag: geact_proto's message cap (DEFAULT_MAX_BYTES, 256 MiB), what the gateway's requests are
    built to; not a deployment choice."""
    drain_timeout_s: Annotated[float, Suppress] = 10.0
    """No flag: a bound on shutdown (the watchdog exits 5 s after it), not a tuning; under `geact serve`
    the launcher's --grace (5 s) ends a worker first."""
    metrics_port: Annotated[int | None, bounded(int, lo=0, hi=65535, optional=True), arg(help=(
        "serve this worker's Prometheus metrics on GET /metrics at this port (0: any free port); off unless "
        "given"))] = None
    metrics_host: str = "127.0.0.1"
    """bind address of --metrics-port"""
    log_level: str = "info"
    """logging level: debug, info, warning, error"""

    def __post_init__(self) -> None:
        if self.kind not in WORKER_STAGES:
            raise ValueError(f"WorkerSettings.kind: expected one of {WORKER_KINDS}, got {self.kind!r}")
        if self.preset is not None and self.checkpoint is not None:
            raise ValueError("WorkerSettings: give one of --preset or --checkpoint, not both")
        if self.torch_threads < 1:
            raise ValueError(f"WorkerSettings.torch_threads: expected >= 1, got {self.torch_threads}")
        if self.metrics_port is not None and not 0 <= self.metrics_port <= 65535:
            raise ValueError(f"WorkerSettings.metrics_port: expected 0..65535 or None, got {self.metrics_port}")
        if self.secure is not None:
            self.bus()  # a bad profile fails here, before the model loads, naming its file

    def bus(self) -> ZenohSettings:
        """The session settings: `zenoh`, on the secured bus as worker-<kind> with --secure."""
        return secured(self.zenoh, self.secure, worker_role(self.kind))

    @property
    def stages(self) -> tuple[Stage, ...]:
        return WORKER_STAGES[self.kind]

    def resolved_id(self) -> str:
        if self.worker_id:
            return self.worker_id
        host = socket.gethostname().replace("/", "_").replace(" ", "_")[:32]
        return f"{self.kind}-{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
