"""`geact serve | worker | gateway`: their command lines are the fields of ServeSettings
(services/launcher.py), WorkerSettings (services/worker_settings.py) and GatewaySettings
(services/gateway/settings.py), derived by tyro as `geact train`'s is from TrainConfig
(geact_server/tyro_cli.py), so a field added there is a flag here. `register(app)` adds them to the
main `geact` app.

Run standalone with `python -m services.cli ...` (the launcher starts its children that way, their
command lines written from those same classes by tyro_cli.to_argv).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
from pathlib import Path

import typer

from geact_server.tyro_cli import command
from services.certs import CertsSettings
from services.gateway.settings import GatewaySettings
from services.launcher import ServeSettings
from services.worker_settings import WorkerSettings


def _source(preset: str | None, checkpoint: str | Path | None) -> tuple[str | None, str | None]:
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


def serve(s: ServeSettings) -> None:
    """Start the gateway and every worker as separate processes; stop them all on Ctrl-C/SIGTERM."""
    from services.launcher import run_stack

    preset, ckpt = _source(s.preset, s.checkpoint)
    _runtime(s.runtime)
    rc = run_stack(dataclasses.replace(s, preset=preset, checkpoint=ckpt))
    # Every child is reaped by now; interpreter teardown (torch, imported for the preset check)
    # took 1.5 s on an idle machine and 15 s on a loaded one, long after the stack was gone.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def worker(settings: WorkerSettings) -> None:
    """Serve one worker kind's stages over Zenoh until SIGTERM/SIGINT."""
    from services.worker import run_worker

    preset, ckpt = _source(settings.preset, settings.checkpoint)
    _runtime(settings.runtime)
    settings = dataclasses.replace(settings, preset=preset, checkpoint=ckpt)
    _logging(settings.log_level)
    rc = run_worker(settings)
    # Everything is undeclared and the session closed by now; skipping interpreter teardown
    # (torch/transformers/zenoh finalizers) makes the exit immediate and never hangs.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def gateway(s: GatewaySettings) -> None:
    """Serve the HTTP API and Zenoh-native observations. Reads GEACT_API_TOKEN (bearer token)."""
    from services.gateway import create_app
    from services.gateway.server import serve_http

    s = dataclasses.replace(s, api_token=GatewaySettings.token_from_env())
    _logging(s.log_level)
    openpi = None
    if s.openpi_port is not None:
        from services.gateway.openpi import OpenpiSettings

        openpi = OpenpiSettings(port=s.openpi_port, host=s.http_host)
    # On SIGTERM serve_http drains first (new requests 503, those in flight finish or get 503 after
    # --drain-timeout), then uvicorn stops; anything still running 2 s after that is cancelled
    # rather than holding the shutdown (all inside the launcher's 5 s grace).
    serve_http(create_app(s, openpi=openpi), drain_s=s.drain_timeout_s, host=s.http_host, port=s.http_port,
               log_level=s.log_level, access_log=False, timeout_graceful_shutdown=2)


def certs(s: CertsSettings) -> None:
    """Write a security profile for the secured bus: a CA, per-role certificates (or passwords), the rules."""
    import json

    from services.certs import make_profile

    print(json.dumps(make_profile(s)))


def register(app: typer.Typer) -> None:
    # Each command's command line is its settings class's fields (nested ones flattened), parsed by tyro.
    command(app, ServeSettings, serve)
    command(app, CertsSettings, certs)
    command(app, WorkerSettings, worker)
    command(app, GatewaySettings, gateway)


def main() -> None:
    app = typer.Typer(add_completion=False, no_args_is_help=True, help="GE-Act serving: serve, worker, gateway.")
    register(app)
    app()


if __name__ == "__main__":
    main()
