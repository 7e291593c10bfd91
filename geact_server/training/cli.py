"""`geact train {coae,svp,idm,cotrain}`: added to the main app by `register(app)`.

Its options are TrainConfig's fields (geact_server/dataclass_cli.py): the type, default and help of
each flag are the field's, so a field added to TrainConfig is a flag of `geact train`."""

from __future__ import annotations

import typer

from geact_server.dataclass_cli import typer_command
from geact_server.training.loop import TrainConfig


def train(**values) -> None:
    """Train one phase (App. B recipes); multi-GPU: `torchrun --nproc-per-node N -m geact_cli train ...`."""
    from geact_proto.dataset import DatasetError

    from geact_server.data.samples import NoUsableSamples
    from geact_server.registry import UnknownNameError
    from geact_server.training.loop import TrainingStopped
    from geact_server.training.loop import train as run

    try:
        path = run(TrainConfig(**values))
    except TrainingStopped as e:
        typer.echo(str(e), err=True)
        raise typer.Exit(128 + e.signum) from None
    except (DatasetError, NoUsableSamples, UnknownNameError, FileNotFoundError, RuntimeError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"checkpoint: {path}")


def register(app: typer.Typer) -> None:
    typer_command(app, TrainConfig, train)
