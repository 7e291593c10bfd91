"""`geact serve | worker | gateway`: `serve`'s options are ServeSettings' fields (generated, as
`geact train`'s are TrainConfig's: geact_server/dataclass_cli.py); `worker` and `gateway` are plain
functions with typer.Option defaults. `register(app)` adds them to the main `geact` app.

Run standalone with `python -m services.cli ...` (the launcher starts its children that way).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Optional

import typer

from geact_proto import WORKER_STAGES
from geact_proto.zconfig import DEFAULT_ENDPOINT

from geact_server.dataclass_cli import typer_command
from services.launcher import ServeSettings

KINDS = list(WORKER_STAGES)


def _source(preset: Optional[str], checkpoint: Optional[Path]) -> tuple[Optional[str], Optional[str]]:
    """--checkpoint DIR (a checkpoint, or a training run: its latest), or --preset NAME (random weights),
    or neither: the shipped checkpoint."""
    if preset is not None and checkpoint is not None:
        raise typer.BadParameter("give one of --preset or --checkpoint, not both", param_hint="--preset/--checkpoint")
    if preset is None and checkpoint is None:
        from geact_server.checkpoint import SHIPPED_DIR, shipped_checkpoint

        checkpoint = shipped_checkpoint()
        if checkpoint is None:
            raise typer.BadParameter(f"no checkpoint under {SHIPPED_DIR} to serve by default: give --checkpoint DIR, "
                                     "or --preset NAME for random weights", param_hint="--preset/--checkpoint")
        print(f"serving the shipped checkpoint {checkpoint}", file=sys.stderr, flush=True)
    elif checkpoint is not None:
        from geact_server.checkpoint import resolve_checkpoint

        checkpoint = resolve_checkpoint(checkpoint)  # a training run's folder: its latest checkpoint (said)
    if preset is not None:
        from geact_server.presets import PRESETS
        from geact_server.registry import UnknownNameError

        try:
            PRESETS.get(preset)
        except UnknownNameError as e:
            raise typer.BadParameter(str(e), param_hint="--preset") from None
    return preset, (str(checkpoint) if checkpoint is not None else None)


def _runtime(name: str) -> str:
    """Checked here, in the launcher, so a misspelt --runtime fails before any worker starts."""
    from geact_server.registry import UnknownNameError
    from geact_server.runtime import RUNTIMES

    try:
        RUNTIMES.get(name)
    except UnknownNameError as e:
        raise typer.BadParameter(str(e), param_hint="--runtime") from None
    return name


def _logging(level: str) -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")


def serve(**values) -> None:
    """Start the gateway and every worker as separate processes; stop them all on Ctrl-C/SIGTERM."""
    from services.launcher import run_stack

    preset, ckpt = _source(values.pop("preset"), values.pop("checkpoint"))
    rc = run_stack(ServeSettings(preset=preset, checkpoint=ckpt, **{**values, "runtime": _runtime(values["runtime"])}))
    # Every child is reaped by now; interpreter teardown (torch, imported for the preset check)
    # took 1.5 s on an idle machine and 15 s on a loaded one, long after the stack was gone.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def worker(
    kind: str = typer.Argument(..., help=f"worker kind, one of {KINDS}"),
    connect: str = typer.Option(DEFAULT_ENDPOINT, help="Zenoh endpoint(s) to connect to, comma-separated"),
    listen: str = typer.Option("", help="Zenoh endpoint(s) to listen on (usually none)"),
    mode: str = typer.Option("peer", help="Zenoh mode: peer or client"),
    preset: Optional[str] = typer.Option(None, help="preset with random weights"),
    checkpoint: Optional[Path] = typer.Option(None, help="checkpoint directory, or a training run's folder "
                                                         "(its latest checkpoint)"),
    seed: int = typer.Option(0, help="weight seed for --preset"),
    worker_id: Optional[str] = typer.Option(None, help="id in liveliness/replica keys (default kind-host-pid)"),
    max_batch: int = typer.Option(8, min=1),
    max_wait_ms: float = typer.Option(1.0, min=0),
    torch_threads: int = typer.Option(int(os.environ.get("GEACT_TORCH_THREADS", "1")), min=1),
    runtime: str = typer.Option("default", help="eager, default or compiled (geact_server/runtime.py)"),
    device: str = typer.Option("cpu", help="torch device, e.g. cuda:0"),
    metrics_port: Optional[int] = typer.Option(None, min=0, max=65535, help="serve this worker's Prometheus "
                                               "metrics on GET /metrics at this port (0: any free port); off "
                                               "unless given"),
    metrics_host: str = typer.Option("127.0.0.1", help="bind address of --metrics-port"),
    log_level: str = typer.Option("info"),
) -> None:
    """Serve one worker kind's stages over Zenoh until SIGTERM/SIGINT."""
    from geact_proto.zconfig import ZenohSettings

    from services.batching import BatchSettings
    from services.worker import WorkerSettings, run_worker

    if kind not in KINDS:
        raise typer.BadParameter(f"expected one of {KINDS}, got {kind!r}", param_hint="KIND")
    preset, ckpt = _source(preset, checkpoint)
    _logging(log_level)
    zs = ZenohSettings.from_strings(listen=listen, connect=connect, mode=mode)
    rc = run_worker(WorkerSettings(
        kind=kind, zenoh=zs, preset=preset, checkpoint=ckpt, seed=seed, worker_id=worker_id,
        batch=BatchSettings(max_batch, max_wait_ms), torch_threads=torch_threads, device=device,
        runtime=_runtime(runtime),
        metrics_port=metrics_port, metrics_host=metrics_host))
    # Everything is undeclared and the session closed by now; skipping interpreter teardown
    # (torch/transformers/zenoh finalizers) makes the exit immediate and never hangs.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def gateway(
    zenoh_listen: str = typer.Option(DEFAULT_ENDPOINT, help="Zenoh endpoint(s) to listen on"),
    connect: str = typer.Option("", help="Zenoh endpoint(s) to connect to, e.g. a router"),
    mode: str = typer.Option("peer", help="Zenoh mode: peer or client"),
    http_host: str = typer.Option("127.0.0.1"),
    http_port: int = typer.Option(8000),
    stage_timeout: float = typer.Option(10.0, min=0.1, help="seconds per stage hop before 503"),
    max_body_mb: float = typer.Option(32.0, help="request body cap (413 above)"),
    body_timeout: float = typer.Option(30.0, min=0.1, max=3600, help="seconds a client may take to send its "
                                                                     "body (408 after; stops slow-loris uploads)"),
    model_name: Optional[str] = typer.Option(None, help="model name until a worker reports one"),
    log_level: str = typer.Option("info"),
    openpi_port: Optional[int] = typer.Option(None, min=0, max=65535,
                                              help="also serve openpi clients (websocket, on --http-host) on this "
                                                   "port; off unless given"),
    console_robots: int = typer.Option(8, min=0, help="GET /console shows the latest request of this many "
                                                      "robots; 0 turns the console off"),
    drain_timeout: float = typer.Option(2.0, min=0.0, help="on SIGTERM: seconds to finish the requests in flight "
                                                           "(new ones get 503) before answering the rest with 503"),
) -> None:
    """Serve the HTTP API and Zenoh-native observations. Reads GEACT_API_TOKEN (bearer token)."""
    from geact_proto.zconfig import ZenohSettings

    from services.gateway import GatewaySettings, StageTimeouts, create_app
    from services.gateway.server import serve_http

    _logging(log_level)
    settings = GatewaySettings(
        zenoh=ZenohSettings.from_strings(listen=zenoh_listen, connect=connect, mode=mode),
        timeouts=StageTimeouts.uniform(stage_timeout), api_token=GatewaySettings.token_from_env(),
        max_body_bytes=int(max_body_mb * 1024 * 1024), body_timeout_s=body_timeout, model_name=model_name,
        console_robots=console_robots)
    openpi = None
    if openpi_port is not None:
        from services.gateway.openpi import OpenpiSettings

        openpi = OpenpiSettings(port=openpi_port, host=http_host)
    # On SIGTERM serve_http drains first (new requests 503, those in flight finish or get 503 after
    # --drain-timeout), then uvicorn stops; anything still running 2 s after that is cancelled
    # rather than holding the shutdown (all inside the launcher's 5 s grace).
    serve_http(create_app(settings, openpi=openpi), drain_s=drain_timeout, host=http_host, port=http_port,
               log_level=log_level, access_log=False, timeout_graceful_shutdown=2)


def register(app: typer.Typer) -> None:
    typer_command(app, ServeSettings, serve)  # its options are ServeSettings' fields
    app.command("worker")(worker)
    app.command("gateway")(gateway)


def main() -> None:
    app = typer.Typer(add_completion=False, no_args_is_help=True, help="GE-Act serving: serve, worker, gateway.")
    register(app)
    app()


if __name__ == "__main__":
    main()
