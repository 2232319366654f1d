"""Entry point of the ``sonar-mast3r`` command.

Each stage's commands live in their own module of this package, exposing
``register(app: typer.Typer) -> None``; heavy imports stay inside the command functions so
that ``--help`` is instant. :class:`SonarMast3rError` is printed as a one-line error (exit 2).
"""

from __future__ import annotations

import importlib
import sys

import typer
from rich.console import Console
from rich.markup import escape

from sonar_mast3r import __version__
from sonar_mast3r.errors import SonarMast3rError

#: Modules of :mod:`sonar_mast3r.cli` whose ``register`` adds commands, in --help order.
COMMAND_MODULES: tuple[str, ...] = (
    "importer",
    "dataset",
    "acoustic",
    "checkpoint",
    "run",
    "evaluate",
    "simulate",
)

app = typer.Typer(
    name="sonar-mast3r",
    help="Metric 3D reconstruction under water from an imaging sonar and a camera "
    "(Sonar-MASt3R). Every command reads and writes plain files; see `COMMAND --help`.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"sonar-mast3r {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Metric 3D reconstruction under water from an imaging sonar and a camera."""


def build_app() -> typer.Typer:
    """Register every stage's commands on :data:`app` (idempotent)."""
    if not getattr(app, "_sm_registered", False):
        for name in COMMAND_MODULES:
            importlib.import_module(f"sonar_mast3r.cli.{name}").register(app)
        app._sm_registered = True  # type: ignore[attr-defined]
    return app


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; user errors print a clear message and exit with status 2."""
    try:
        build_app()(args=argv, standalone_mode=True)
    except SonarMast3rError as exc:
        # the message names user paths and values: "[abc]" in it is text, not rich markup
        Console(stderr=True).print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        sys.exit(2)


if __name__ == "__main__":
    main()
