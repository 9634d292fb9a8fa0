"""The ``munin`` command line: one root app, thin commands that parse options and call plain
functions. Each command group lives in ``munin_cli/commands/<name>.py`` with a
``register(app)`` function; add it to ``_COMMAND_MODULES`` below.

Errors: every :class:`munin_cli.errors.MuninError` becomes one line on stderr and its exit
code (2 bad input, 1 safety stop / device fault); Ctrl-C exits 130.
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path
from typing import Annotated

import typer

from munin_cli.context import Context
from munin_cli.errors import MuninError

app = typer.Typer(
    name="munin",
    help=(
        "Friction identification, observer design, admittance control and validation for "
        "the Munin planar parallel haptic master. Runs on the built-in simulator unless a "
        "hardware device (udp://HOST:PORT) is given."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# command modules, each with register(app)
_COMMAND_MODULES = [
    "munin_cli.commands.model",
    "munin_cli.commands.observer",
    "munin_cli.commands.admittance",
    "munin_cli.commands.simulate", "munin_cli.commands.runs",
    "munin_cli.commands.friction",
    "munin_cli.commands.hardware",
    "munin_cli.commands.validate", "munin_cli.commands.report", "munin_cli.commands.campaign",
    "munin_cli.commands.limits",
]


@app.callback()
def _root(
    ctx: typer.Context,
    data_dir: Annotated[
        Path, typer.Option("--data-dir", help="Folder for runs, friction tables, observers.")
    ] = Path("data"),
    reports_dir: Annotated[
        Path, typer.Option("--reports-dir", help="Folder for generated reports.")
    ] = Path("reports"),
) -> None:
    ctx.obj = Context(data_dir=data_dir, reports_dir=reports_dir)


for _name in _COMMAND_MODULES:
    importlib.import_module(_name).register(app)


_NUMPY_REPR = re.compile(r"np\.(float|int|bool_|str_)\w*\(([^()]*)\)")


def _click_exceptions():
    """The click exception module: typer >= 0.2x vendors click as ``typer._click``, older
    typer versions depend on the ``click`` package."""
    try:
        from typer._click import exceptions
    except ImportError:  # pragma: no cover - older typer with click as a dependency
        from click import exceptions
    return exceptions


def _os_error_line(exc: OSError) -> str:
    """``<path>: <errno text>`` of an OS error that no layer below turned into a DiskError."""
    where = ": ".join(str(f) for f in (exc.filename, exc.filename2) if f)
    text = exc.strerror or str(exc) or type(exc).__name__
    return f"{where}: {text}" if where else f"{type(exc).__name__}: {text}"


def main(argv: list[str] | None = None) -> None:
    """Console entry point: runs the app and maps errors to one stderr line and exit codes.

    Commands return None; a command that must end with a given code raises
    ``typer.Exit(code)`` (in non-standalone mode click hands that code back here)."""
    cx = _click_exceptions()
    try:
        rv = app(args=argv, prog_name="munin", standalone_mode=False)
    except MuninError as exc:
        msg = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
        msg = _NUMPY_REPR.sub(r"\2", msg)  # np.float64(0.5) -> 0.5: users see numbers, not reprs
        print(f"munin: error: {msg}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except OSError as exc:  # a file operation the OS refused (full disk, read-only, ...): exit 1, one line
        print(f"munin: error: {_os_error_line(exc)}", file=sys.stderr)
        sys.exit(1)
    except (KeyboardInterrupt, typer.Abort):
        print("munin: interrupted", file=sys.stderr)
        sys.exit(130)
    except cx.ClickException as exc:  # usage errors: unknown option, missing value, ...
        exc.show()
        sys.exit(exc.exit_code)
    sys.exit(rv if isinstance(rv, int) and not isinstance(rv, bool) else 0)
