"""`geact serve`: the gateway and every worker as separate OS processes on loopback Zenoh.

The gateway listens on the Zenoh endpoint and every worker connects to it (peer mode, no router
needed on one machine). Children get PR_SET_PDEATHSIG (set after exec by services.pdeathsig, not
in a preexec_fn) so they die with the launcher even if it is SIGKILLed; on SIGTERM/SIGINT the
launcher stops them itself, the gateway first: it refuses new requests with 503 and finishes the
ones in flight while the workers still serve them; then the workers. Each gets SIGTERM, a grace
period from that signal, then SIGKILL.

Each child's command line is a GatewaySettings / WorkerSettings built from ServeSettings
(`gateway_settings`, `worker_settings`) and written as flags by geact_server.dataclass_cli.to_argv:
the flags `geact gateway` / `geact worker` generate from those same classes parse it back.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from geact_proto import ACTION_KEY_TEMPLATE, OBSERVATION_KEY_TEMPLATE, WORKER_STAGES
from geact_proto.zconfig import DEFAULT_ENDPOINT, ZenohSettings, split_endpoints

from geact_server.dataclass_cli import option, to_argv
from services.batching import BatchSettings
from services.gateway.settings import GatewaySettings, StageTimeouts
from services.pdeathsig import with_pdeathsig
from services.worker import RUNTIME_HELP, WorkerSettings


def free_port() -> int:
    """A TCP port free on loopback now (the OS picks it), for a stack that must not collide."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_settings(**kw) -> "ServeSettings":
    """ServeSettings on free loopback ports: HTTP and the gateway's Zenoh listener (demo, recipe eval)."""
    return ServeSettings(http_port=free_port(), zenoh_listen=f"tcp/127.0.0.1:{free_port()}", **kw)


def parse_replicas(text: str) -> dict[str, int]:
    """'svp=2,idm=1' -> {'grounding': 1, 'svp': 2, 'idm': 1} (every kind at least once)."""
    out = {k: 1 for k in WORKER_STAGES}
    for part in (p.strip() for p in (text or "").split(",") if p.strip()):
        kind, _, n = part.partition("=")
        if kind not in WORKER_STAGES or not n.isdigit() or int(n) < 1:
            raise ValueError(f"--replicas: expected kind=N with kind in {list(WORKER_STAGES)} and N >= 1, "
                             f"got {part!r}")
        out[kind] = int(n)
    return out


def replicas_text(replicas: dict[str, int]) -> str:
    """parse_replicas' inverse: {'grounding': 1, 'svp': 2, 'idm': 1} -> 'grounding=1,svp=2,idm=1'."""
    return ",".join(f"{kind}={n}" for kind, n in replicas.items())


@dataclass(frozen=True)
class ServeSettings:
    """`geact serve`'s options are these fields (geact_server/dataclass_cli.py: type, default, help)."""

    preset: Optional[str] = option(None, "preset with RANDOM weights (debug, small, sim, paper)")
    checkpoint: Optional[str] = option(None, "checkpoint directory, or a training run's folder (its latest "
                                       "checkpoint); default: the shipped checkpoints/sim", metavar="DIR")
    http_host: str = option("127.0.0.1", "HTTP bind address (loopback by default)")
    http_port: int = option(8000, "HTTP port")
    zenoh_listen: str = option(DEFAULT_ENDPOINT, "Zenoh endpoint the gateway listens on")
    replicas: dict[str, int] = option(factory=lambda: parse_replicas(""), help="replicas per worker kind, e.g. "
                                      "svp=2,idm=2", cli_type=str, parse=parse_replicas, unparse=replicas_text,
                                      cli_default="")
    torch_threads: int = option(1, "torch threads per worker process", min=1)
    runtime: str = option("default", f"how workers run the model: {RUNTIME_HELP}")
    batch: BatchSettings = field(default_factory=BatchSettings)  # --max-batch, --max-wait-ms: every worker's
    stage_timeout_s: float = option(10.0, "seconds per stage hop before 503", min=0.1, max=600, flag="--stage-timeout")
    ready_timeout_s: float = option(180.0, "seconds to wait for /readyz", flag="--ready-timeout")
    grace_s: float = option(5.0, "on stop: seconds each child has after SIGTERM before SIGKILL", min=0,
                            flag="--grace")
    state_file: Optional[str] = option(None, "write the children's pids here (JSON; tests, tooling)")
    openpi_port: Optional[int] = option(None, "also serve openpi clients (websocket) on this port; off unless given",
                                        min=0, max=65535)
    worker_metrics_port: Optional[int] = option(None, "workers serve Prometheus metrics on this port and the next "
                                                "ones, one each (printed); off unless given", min=1, max=65535)

    def __post_init__(self) -> None:
        if (self.preset is None) == (self.checkpoint is None):
            raise ValueError("serve: give exactly one of --preset or --checkpoint")


def gateway_settings(s: ServeSettings) -> GatewaySettings:
    """The gateway `geact serve` starts: listening on --zenoh-listen, serving HTTP (and openpi) as asked."""
    return GatewaySettings(zenoh=ZenohSettings(listen=split_endpoints(s.zenoh_listen)),
                           timeouts=StageTimeouts.uniform(s.stage_timeout_s),
                           model_name=f"geact-{s.preset}" if s.preset else "geact",
                           http_host=s.http_host, http_port=s.http_port, openpi_port=s.openpi_port)


def worker_settings(s: ServeSettings, kind: str, metrics_port: Optional[int] = None) -> WorkerSettings:
    """A worker `geact serve` starts: connected to the gateway's endpoint, serving --preset or --checkpoint."""
    return WorkerSettings(kind=kind, zenoh=ZenohSettings(connect=split_endpoints(s.zenoh_listen)), preset=s.preset,
                          checkpoint=s.checkpoint, batch=s.batch,
                          torch_threads=s.torch_threads, runtime=s.runtime, metrics_port=metrics_port)


class Stack:
    def __init__(self, s: ServeSettings):
        self.s = s
        self.children: list[tuple[str, subprocess.Popen]] = []
        self.metrics_urls: dict[str, str] = {}  # worker name -> its /metrics (--worker-metrics-port)
        self.sigterm_at: dict[str, float] = {}
        # name -> the command without the shim: the state file's `args`, what the soak harness re-runs
        # for a replacement (the shim's line names the launcher as the parent to die with).
        self.commands: dict[str, list[str]] = {}
        # Every child's settings, built (and so checked) before any child starts; each child's command
        # line is its settings written as flags (dataclass_cli.to_argv), parsed back by services/cli.py.
        self.plan: list[tuple[str, GatewaySettings | WorkerSettings]] = [("gateway", gateway_settings(s))]
        for kind, n in s.replicas.items():
            for i in range(n):
                port = None
                if s.worker_metrics_port is not None:
                    port = s.worker_metrics_port + len(self.plan) - 1  # the gateway is child 0
                    self.metrics_urls[f"{kind}-{i}"] = f"http://127.0.0.1:{port}/metrics"
                self.plan.append((f"{kind}-{i}", worker_settings(s, kind, port)))

    def _spawn(self, name: str, args: list[str]) -> None:
        cmd = [sys.executable, "-m", "services.cli", *args]
        # An exec shim, not preexec_fn: nothing of Python runs in the child between fork and exec.
        proc = subprocess.Popen(with_pdeathsig(cmd))
        self.commands[name] = cmd
        self.children.append((name, proc))
        print(f"geact serve: started {name} (pid {proc.pid})", flush=True)

    def start(self) -> None:
        for name, settings in self.plan:
            self._spawn(name, ["gateway" if isinstance(settings, GatewaySettings) else "worker", *to_argv(settings)])
        self.write_state()

    def write_state(self) -> None:
        if self.s.state_file:
            state = {"launcher": os.getpid(), "url": self.url,
                     "children": [{"name": n, "pid": p.pid, "args": self.commands[n]}
                                  for n, p in self.children],
                     "worker_metrics": self.metrics_urls,
                     "sigterm_at": self.sigterm_at}  # child name -> time.time() it was sent SIGTERM
            tmp = Path(self.s.state_file + ".tmp")
            tmp.write_text(json.dumps(state))
            tmp.replace(self.s.state_file)

    @property
    def url(self) -> str:
        return f"http://{self.s.http_host}:{self.s.http_port}"

    def wait_ready(self, stop: threading.Event) -> bool:
        import httpx

        deadline = time.monotonic() + self.s.ready_timeout_s
        while time.monotonic() < deadline and not stop.is_set():
            for name, p in self.children:
                if p.poll() is not None:
                    print(f"geact serve: {name} exited with {p.returncode} before the stack was ready", flush=True)
                    return False
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return True
            except httpx.HTTPError:
                pass
            stop.wait(0.25)
        return False

    def stop(self) -> None:
        """The gateway first (its drain needs the workers), then every worker at once."""
        self._stop([(n, p) for n, p in self.children if n == "gateway"])
        self._stop([(n, p) for n, p in self.children if n != "gateway"])

    def _stop(self, group: list[tuple[str, subprocess.Popen]]) -> None:
        for name, p in group:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                self.sigterm_at[name] = time.time()
        self.write_state()
        deadline = time.monotonic() + self.s.grace_s
        for name, p in group:
            try:
                p.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"geact serve: {name} did not stop in {self.s.grace_s} s, killing it", flush=True)
                p.kill()
                p.wait(5)


def run_stack(s: ServeSettings) -> int:
    try:
        stack = Stack(s)
    except ValueError as e:  # a child's settings (e.g. a metrics port past 65535): before any child starts
        print(f"geact serve: {e}", flush=True)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        stack.start()
        if not stack.wait_ready(stop):
            if not stop.is_set():
                print("geact serve: the stack did not become ready; stopping", flush=True)
                return 1
            return 0
        src = f"preset '{s.preset}' (RANDOM weights)" if s.preset else f"checkpoint {s.checkpoint}"
        print(f"geact serve: ready at {stack.url} ({src}); docs at {stack.url}/docs", flush=True)
        if s.openpi_port is not None:
            print(f"geact serve: openpi clients: ws://{s.http_host}:{s.openpi_port}", flush=True)
        for name, url in stack.metrics_urls.items():
            print(f"geact serve: {name} metrics at {url}", flush=True)
        print(f"geact serve: actions are published on {ACTION_KEY_TEMPLATE}, observations accepted on "
              f"{OBSERVATION_KEY_TEMPLATE} (Zenoh {s.zenoh_listen})", flush=True)
        while not stop.wait(0.5):
            for name, p in stack.children:
                if p.poll() is not None and not getattr(p, "_reported", False):
                    p._reported = True  # type: ignore[attr-defined]
                    print(f"geact serve: {name} exited with {p.returncode}", flush=True)
        return 0
    finally:
        stack.stop()
        print("geact serve: stopped", flush=True)
