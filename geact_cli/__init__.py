"""The `geact` command line: the one package above all others (docs/architecture.md).

Each subsystem keeps its own commands beside it and adds them with `register(app)`; only this
package imports them all, so no package below it imports one above (the import-linter contracts
in pyproject.toml check it):

    geact models | bench | demo          geact_server/cli.py
    geact train PHASE                    geact_server/training/cli.py
    geact toy                            geact_server/toy/cli.py
    geact serve | worker | gateway       services/cli.py
    geact recipe NAME                    recipes/cli.py

Run as the `geact` console script or `python -m geact_cli` (torchrun: `-m geact_cli train ...`).
"""

from __future__ import annotations

import typer

from geact_server.cli import register as register_server
from geact_server.toy.cli import register as register_toy
from geact_server.training.cli import register as register_train
from recipes.cli import register as register_recipe
from services.cli import register as register_services

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="GE-Act 2.0: world-action model serving and training stack.")


def version_text() -> str:
    """The package versions and the wire protocol (docs/serving.md, "Compatibility"; CHANGELOG.md)."""
    from importlib.metadata import PackageNotFoundError, version

    from geact_proto import PROTOCOL_VERSION

    def v(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"

    return f"geact {v('geact')} (geact-proto {v('geact-proto')}, wire protocol {PROTOCOL_VERSION})"


def _version(value: bool) -> None:
    if value:
        typer.echo(version_text())
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="print the versions and the wire protocol, then exit")) -> None:
    """GE-Act 2.0: world-action model serving and training stack."""

register_server(app)
register_train(app)
register_recipe(app)
register_toy(app)
register_services(app)

__all__ = ["app"]
