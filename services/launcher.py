"""`geact serve`: the gateway and every worker as separate OS processes on loopback Zenoh.

The gateway listens on the Zenoh endpoint and every worker connects to it (peer mode, no router
needed on one machine). Children get PR_SET_PDEATHSIG (set after exec by services.pdeathsig, not
in a preexec_fn) so they die with the launcher even if it is SIGKILLed; on SIGTERM/SIGINT the
launcher stops them itself, the gateway first: it refuses new requests with 503 and finishes the
ones in flight while the workers still serve them; then the workers. Each gets SIGTERM, a grace
period from that signal, then SIGKILL.

Nothing starts on a port that is taken (services/ports.py), "ready" is printed only when /readyz
answers with this launch's instance id, and a child that dies (while starting or later) stops the
whole stack with a non-zero exit and that child's last log lines, unless --keep-going leaves worker
replacement to an outside supervisor (the soak harness).

Each child's command line is a GatewaySettings / WorkerSettings built from ServeSettings
(`gateway_settings`, `worker_settings`) and written as flags by geact_server.tyro_cli.to_argv from
the tyro CLI of that same class, which `geact gateway` / `geact worker` parse it with (to_argv checks
that it parses back to the same settings, so the two cannot drift apart).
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
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from tyro.conf import arg

from geact_proto import ACTION_KEY_TEMPLATE, OBSERVATION_KEY_TEMPLATE, WORKER_KINDS
from geact_proto.zconfig import DEFAULT_ENDPOINT, ZenohSettings, secured, split_endpoints
from geact_proto.zsecurity import GATEWAY

from geact_server.tyro_cli import bounded, one_of, text_form, to_argv
from services.batching import BatchSettings
from services.gateway.settings import GatewaySettings, StageTimeouts
from services.pdeathsig import with_pdeathsig
from services.ports import check_free, endpoint_port
from services.worker_settings import AUTOCAST_DTYPES, CHECKPOINT_HELP, DTYPE_HELP, RUNTIME_HELP, SHIPPED, WorkerSettings


def free_port() -> int:
    """A TCP port free on loopback now (the OS picks it), for a stack that must not collide."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_settings(**kw) -> ServeSettings:
    """ServeSettings on free loopback ports: HTTP and the gateway's Zenoh listener (demo, recipe eval)."""
    return ServeSettings(http_port=free_port(), zenoh_listen=f"tcp/127.0.0.1:{free_port()}", **kw)


def per_kind(text: str, flag: str, default: int) -> dict[str, int]:
    """'svp=2,idm=3' -> {'grounding': default, 'svp': 2, 'idm': 3}; a bad item is a ValueError naming `flag`."""
    out = {k: default for k in WORKER_KINDS}
    for part in (p.strip() for p in (text or "").split(",") if p.strip()):
        kind, _, n = part.partition("=")
        if kind not in WORKER_KINDS or not n.isdigit() or int(n) < 1:
            raise ValueError(f"{flag}: expected kind=N with kind in {list(WORKER_KINDS)} and N >= 1, got {part!r}")
        out[kind] = int(n)
    return out


def parse_replicas(text: str) -> dict[str, int]:
    """'svp=2,idm=1' -> {'grounding': 1, 'svp': 2, 'idm': 1} (every kind at least once)."""
    return per_kind(text, "--replicas", 1)


def replicas_text(replicas: dict[str, int]) -> str:
    """parse_replicas' inverse: {'grounding': 1, 'svp': 2, 'idm': 1} -> 'grounding=1,svp=2,idm=1'."""
    return ",".join(f"{kind}={n}" for kind, n in replicas.items())


# One torch thread per worker unless told: measured on 2 cores (docs/serving.md, "Threads"), two per
# svp and idm worker made POST /act slower (230 against 203 ms p50): the plan and IDM stages' small ops
# lose more to thread hand-offs than they gain, and only encode got faster.
DEFAULT_TORCH_THREADS = 1


def parse_threads(text: str) -> dict[str, int]:
    """'2' -> 2 for every worker kind; 'svp=2,idm=2' -> those, DEFAULT_TORCH_THREADS for the rest."""
    text = (text or "").strip()
    if text.isdigit():
        if int(text) < 1:
            raise ValueError(f"--torch-threads: expected N >= 1 or kind=N,..., got {text!r}")
        return {k: int(text) for k in WORKER_KINDS}
    return per_kind(text, "--torch-threads", DEFAULT_TORCH_THREADS)


@dataclass(frozen=True)
class ServeSettings:
    """`geact serve`'s command line is these fields (tyro, geact_server/tyro_cli.py: type, default,
    docstring). Neither preset nor checkpoint: the shipped checkpoint, which `geact serve` resolves."""

    preset: str | None = None
    """preset with RANDOM weights (debug, small, sim, paper)"""
    checkpoint: Annotated[str | None, arg(metavar="DIR", help=CHECKPOINT_HELP, help_behavior_hint=SHIPPED)] = None
    http_host: str = "127.0.0.1"
    """HTTP bind address (loopback by default)"""
    http_port: int = 8000
    """HTTP port"""
    zenoh_listen: str = DEFAULT_ENDPOINT
    """Zenoh endpoint the gateway listens on"""
    secure: Annotated[str | None, arg(metavar="DIR")] = None
    """run the whole stack on the secured bus of this profile (`geact certs DIR`): TLS, each process its own
    certificate or password, the gateway's access control (docs/serving.md, "The secured bus")"""
    replicas: Annotated[dict[str, int], text_form(parse_replicas, replicas_text, metavar="KIND=N,...")] = field(
        default_factory=lambda: parse_replicas(""))
    """replicas per worker kind, e.g. svp=2,idm=2"""
    torch_threads: Annotated[dict[str, int], text_form(parse_threads, replicas_text, metavar="N|KIND=N,...")] = \
        field(default_factory=lambda: parse_threads(""))
    """torch threads per worker: N for every kind, or per kind, e.g. svp=2 (the rest 1)"""
    runtime: Annotated[str, arg(help=f"how workers run the model: {RUNTIME_HELP}")] = "default"
    dtype: Annotated[str, one_of(AUTOCAST_DTYPES), arg(help=f"workers' {DTYPE_HELP}")] = "fp32"
    batch: BatchSettings = field(default_factory=BatchSettings)
    """every worker's dynamic batching"""
    stage_timeout_s: Annotated[float, bounded(float, lo=0.1, hi=600), arg(name="stage-timeout")] = 10.0
    """seconds per stage hop before 503"""
    ready_timeout_s: Annotated[float, arg(name="ready-timeout")] = 180.0
    """seconds to wait for /readyz"""
    grace_s: Annotated[float, bounded(float, lo=0), arg(name="grace")] = 5.0
    """on stop: seconds each child has after SIGTERM before SIGKILL"""
    # the gateway's own flag, passed on: it drains first, inside its --grace
    drain_timeout_s: Annotated[float, bounded(float, lo=0), arg(name="drain-timeout", help=(
        "on stop: seconds the gateway lets the requests in flight finish (new ones get 503) before answering the "
        "rest with 503; keep it below --grace"))] = GatewaySettings.drain_timeout_s
    state_file: str | None = None
    """write the children's pids here (JSON; tests, tooling)"""
    openpi_port: Annotated[int | None, bounded(int, lo=0, hi=65535, optional=True)] = None
    """also serve openpi clients (websocket) on this port; off unless given"""
    worker_metrics_port: Annotated[int | None, bounded(int, lo=1, hi=65535, optional=True), arg(help=(
        "workers serve Prometheus metrics on this port and the next ones, one each (printed); off unless "
        "given"))] = None
    keep_going: Annotated[bool, arg(help=(
        "keep serving when a worker dies (an outside supervisor replaces it, as the soak harness does); without "
        "it any child's exit stops the stack with exit status 1"))] = False

    def __post_init__(self) -> None:
        if self.preset is not None and self.checkpoint is not None:
            raise ValueError("serve: give one of --preset or --checkpoint, not both")
        if isinstance(self.torch_threads, int):  # ServeSettings(torch_threads=2): every kind
            object.__setattr__(self, "torch_threads", parse_threads(str(self.torch_threads)))
        if self.secure is not None:  # checked before any child starts: a bad profile names its file now
            secured(ZenohSettings(listen=split_endpoints(self.zenoh_listen)), self.secure, GATEWAY)


def gateway_settings(s: ServeSettings, instance_id: str | None = None) -> GatewaySettings:
    """The gateway `geact serve` starts: listening on --zenoh-listen, serving HTTP (and openpi) as asked."""
    return GatewaySettings(zenoh=ZenohSettings(listen=split_endpoints(s.zenoh_listen)),
                           timeouts=StageTimeouts.uniform(s.stage_timeout_s),
                           model_name=f"geact-{s.preset}" if s.preset else "geact", instance_id=instance_id,
                           http_host=s.http_host, http_port=s.http_port, openpi_port=s.openpi_port,
                           drain_timeout_s=s.drain_timeout_s, secure=s.secure)


def worker_settings(s: ServeSettings, kind: str, metrics_port: int | None = None) -> WorkerSettings:
    """A worker `geact serve` starts: connected to the gateway's endpoint, serving --preset or --checkpoint."""
    return WorkerSettings(kind=kind, zenoh=ZenohSettings(connect=split_endpoints(s.zenoh_listen)), preset=s.preset,
                          checkpoint=s.checkpoint, batch=s.batch, torch_threads=s.torch_threads[kind],
                          runtime=s.runtime, dtype=s.dtype, metrics_port=metrics_port, secure=s.secure)


class Stack:
    def __init__(self, s: ServeSettings):
        self.s = s
        self.children: list[tuple[str, subprocess.Popen]] = []
        self.metrics_urls: dict[str, str] = {}  # worker name -> its /metrics (--worker-metrics-port)
        self.sigterm_at: dict[str, float] = {}
        # name -> the command without the shim: the state file's `args`, what the soak harness re-runs
        # for a replacement (the shim's line names the launcher as the parent to die with).
        self.commands: dict[str, list[str]] = {}
        self.instance = uuid.uuid4().hex[:12]  # the gateway's /readyz says it: our gateway, not another server
        self.tails: dict[str, deque] = {}  # child name -> its last output lines (printed when it dies)
        self.forwarders: dict[str, threading.Thread] = {}  # child name -> the thread copying its output
        # Every child's settings, built (and so checked) before any child starts; each child's command
        # line is its settings written as flags (tyro_cli.to_argv), parsed back by services/cli.py.
        self.child_settings: list[tuple[str, GatewaySettings | WorkerSettings]] = [
            ("gateway", gateway_settings(s, self.instance))]
        for kind in WORKER_KINDS:  # every worker kind geact_proto.PIPELINE names, at least once
            for i in range(s.replicas.get(kind, 1)):
                port = None
                if s.worker_metrics_port is not None:
                    port = s.worker_metrics_port + len(self.child_settings) - 1  # the gateway is child 0
                    self.metrics_urls[f"{kind}-{i}"] = f"http://127.0.0.1:{port}/metrics"
                self.child_settings.append((f"{kind}-{i}", worker_settings(s, kind, port)))

    def ports(self) -> list[tuple[str, str, int]]:
        """(flag, host, port) of every port this stack's children will listen on."""
        s, out = self.s, [("--http-port", self.s.http_host, self.s.http_port)]
        if s.openpi_port:
            out.append(("--openpi-port", s.http_host, s.openpi_port))
        for ep in split_endpoints(s.zenoh_listen):
            if (hp := endpoint_port(ep)) is not None:
                out.append(("--zenoh-listen", *hp))
        out += [("--worker-metrics-port", w.metrics_host, w.metrics_port)
                for _, w in self.child_settings if isinstance(w, WorkerSettings) and w.metrics_port]
        return out

    def command(self, args: list[str]) -> list[str]:
        """A child's command line: `geact gateway|worker` with its flags (tests substitute stand-ins)."""
        return [sys.executable, "-m", "services.cli", *args]

    def _spawn(self, name: str, args: list[str]) -> None:
        cmd = self.command(args)
        # An exec shim, not preexec_fn: nothing of Python runs in the child between fork and exec.
        # Its output goes through us (unchanged) so the last lines can be shown when it dies.
        proc = subprocess.Popen(with_pdeathsig(cmd), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.commands[name] = cmd
        self.children.append((name, proc))
        self.tails[name] = tail = deque(maxlen=TAIL_LINES)
        self.forwarders[name] = t = threading.Thread(target=_forward, args=(proc.stdout, tail), name=f"out-{name}",
                                                      daemon=True)
        t.start()
        print(f"geact serve: started {name} (pid {proc.pid})", flush=True)

    def report_exit(self, name: str, p: subprocess.Popen) -> None:
        """A child is gone: its exit status and its last lines (what it said before dying)."""
        if name in self.forwarders:  # it ends at the child's end of output: then every last line is in
            self.forwarders[name].join(2.0)  # (bounded: a grandchild may still hold the pipe open)
        lines = list(self.tails.get(name, ()))
        print(f"geact serve: {name} (pid {p.pid}) exited with {p.returncode}; its last {len(lines)} lines:",
              flush=True)
        for line in lines:
            print(f"  | {line}", flush=True)

    def dead_child(self) -> tuple[str, subprocess.Popen] | None:
        for name, p in self.children:
            if p.poll() is not None and not getattr(p, "_reported", False):
                p._reported = True  # type: ignore[attr-defined]
                return name, p
        return None

    def start(self) -> None:
        for name, settings in self.child_settings:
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
            if (dead := self.dead_child()) is not None:
                print(f"geact serve: {dead[0]} died before the stack was ready", flush=True)
                self.report_exit(*dead)
                return False
            try:
                r = httpx.get(f"{self.url}/readyz", timeout=1.0)
                theirs = r.json().get("instance") if r.headers.get("content-type", "").startswith("application/json") \
                    else None
                if theirs != self.instance:  # checked before start: someone took the port since
                    print(f"geact serve: {self.url}/readyz is answered by another server (instance {theirs!r}, ours "
                          f"{self.instance!r})", flush=True)
                    return False
                if r.status_code == 200:
                    return True
            except (httpx.HTTPError, ValueError):
                pass
            stop.wait(0.25)
        if not stop.is_set():
            print(f"geact serve: /readyz did not answer 200 within --ready-timeout {self.s.ready_timeout_s} s",
                  flush=True)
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


TAIL_LINES = 20


def _forward(stream, tail: deque) -> None:
    """Copy a child's output to ours line by line, keeping the last TAIL_LINES."""
    for raw in iter(stream.readline, b""):
        line = raw.decode(errors="replace").rstrip("\n")
        tail.append(line)
        print(line, flush=True)
    stream.close()


def run_stack(s: ServeSettings) -> int:
    try:
        stack = Stack(s)
    except ValueError as e:  # a child's settings (e.g. a metrics port past 65535): before any child starts
        print(f"geact serve: {e}", flush=True)
        return 2
    taken = check_free(stack.ports())
    if taken:
        for line in taken:
            print(f"geact serve: {line}", flush=True)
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
        if s.secure is not None:
            print(f"geact serve: the bus is secured by {s.secure} (TLS on the same host:port; a robot connects with "
                  f"--secure {s.secure} and its own robot-<id> credentials)", flush=True)
        while not stop.wait(0.5):
            if (dead := stack.dead_child()) is not None:
                stack.report_exit(*dead)
                if dead[0] == "gateway" or not s.keep_going:
                    print("geact serve: stopping the rest of the stack", flush=True)
                    return 1
        return 0
    finally:
        stack.stop()
        print("geact serve: stopped", flush=True)
