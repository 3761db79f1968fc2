"""The one command-line interface: `supportmap COMMAND ...`.

Each command lives in ``supportmap/commands/<group>.py`` and calls the same
functions as the Python API. Library code raises SupportMapError; only here is
it turned into a one-line message and an exit code (traceback with --debug).
"""

from __future__ import annotations

import logging
import sys

import typer

from supportmap import __version__
from supportmap.commands import data, evaluate, pipeline_cmd, register, synth, train
from supportmap.datasets.errors import SupportMapError
from supportmap.commands.common import state

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="supportmap: support relations and support order from RGB-D views of clutter.")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"supportmap {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks and debug logging."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    state.debug = debug
    state.quiet = quiet
    logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


for module in (data, synth, register, pipeline_cmd, train, evaluate):
    module.add_commands(app)


def main() -> None:
    """Console-script entry point."""
    try:
        app(standalone_mode=False)
    except SupportMapError as exc:
        if state.debug:
            raise
        typer.secho(f"error: {exc}", err=True, fg="red")
        sys.exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True, fg="red")
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        sys.exit(1)
    except Exception as exc:  # click usage errors arrive here in non-standalone mode
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        if state.debug:
            raise
        typer.secho(f"error: {type(exc).__name__}: {exc} (run with --debug for the traceback)", err=True, fg="red")
        sys.exit(1)


if __name__ == "__main__":
    main()
