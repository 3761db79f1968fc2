"""The one command-line interface: `supportmap COMMAND ...`.

Each command lives in ``supportmap/commands/<group>.py`` and calls the same
functions as the Python API. Library code raises SupportMapError; only here is
it turned into a one-line message and an exit code (traceback with --debug).
"""

from __future__ import annotations

import logging
import os
import sys

# One BLAS thread per Python thread, unless the environment says otherwise (read when numpy loads, so before
# any import below): the stages bring their own threads (registration.workers, pipeline.workers, two by
# default on the 2-core machines this runs on), and OpenBLAS's pool of a thread per core beside each of them
# oversubscribes the cores and spins. `supportmap register` on 12 7-Scenes frames: process CPU 6.4 -> 5.6 s
# (median of 3 alternating runs), poses byte-identical.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer

from supportmap import __version__
from supportmap.commands import capture, data, evaluate, pipeline_cmd, register, synth, train
from supportmap.commands import next_view, watch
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


for module in (data, capture, synth, register, pipeline_cmd, train, evaluate, next_view, watch):
    module.add_commands(app)


def _usage_error_types() -> tuple[type, ...]:
    """Click's exception classes: typer ships its own copy of click, and plain click may be installed too."""
    types: list[type] = []
    try:
        from typer._click.exceptions import ClickException as TyperClickException

        types.append(TyperClickException)
    except ImportError:
        pass
    try:
        import click

        types.append(click.ClickException)
    except ImportError:
        pass
    return tuple(types)


def _exit(code: int) -> None:
    """Leave with ``code`` once the background imports are done.

    A process that exits while another thread is still inside ``import open3d`` can crash in the library's
    static destructors (rc 134 or 139 instead of the code asked for), so they are joined first; a second
    interrupt while waiting leaves at once, without running any more Python clean-up.
    """
    from supportmap.startup import await_prewarm

    try:
        await_prewarm()
    except KeyboardInterrupt:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def main() -> None:
    """Console-script entry point: 0 done, 2 bad input or usage, 1 internal error, 130 interrupted."""
    usage_errors = _usage_error_types()
    try:
        app(standalone_mode=False)
    except SupportMapError as exc:
        if state.debug:
            raise
        typer.secho(f"error: {_printable(str(exc))}", err=True, fg="red")
        _exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True, fg="red")
        _exit(130)
    except typer.Exit as exc:
        _exit(exc.exit_code)
    except typer.Abort:
        typer.secho("aborted", err=True, fg="red")
        _exit(130)
    except SystemExit as exc:
        _exit(exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1))
    except usage_errors as exc:  # an unknown option, a missing argument, a bad value: the usage and rc 2
        exc.show()
        _exit(2 if getattr(exc, "exit_code", 2) in (None, 0, 1) else exc.exit_code)
    except MemoryError:
        if state.debug:
            raise
        typer.secho("error: out of memory (try fewer views with --views, or a machine with more memory)",
                    err=True, fg="red")
        _exit(1)
    except Exception as exc:  # noqa: BLE001 - the one place an unexpected error becomes a message and rc 1
        if state.debug:
            raise
        typer.secho(f"error: {type(exc).__name__}: {_printable(str(exc))} (an internal error; run with --debug "
                    f"for the traceback)", err=True, fg="red")
        _exit(1)
    _exit(0)


def _printable(text: str) -> str:
    """``text`` as the terminal can show it: undecodable bytes of file names escaped, never an encoding error."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


if __name__ == "__main__":
    main()
