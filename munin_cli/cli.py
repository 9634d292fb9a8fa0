"""The ``munin`` command line: one root app, thin commands that parse options and call plain
functions. Each command group lives in ``munin_cli/commands/<name>.py`` with a
``register(app)`` function; add it to ``_COMMAND_MODULES`` below.

Conventions every command follows (README "CLI conventions"):

- global options ``--data-dir``, ``--reports-dir`` (also from ``MUNIN_DATA_DIR``,
  ``MUNIN_REPORTS_DIR``) and ``--quiet`` go before or after the command;
- every error is one line ``munin: error: ...`` on stderr naming what the user typed, with its
  exit code (2 bad input or usage, 1 safety stop / device fault); usage errors too (click's
  "Usage: ... Error: ..." block is replaced);
- Ctrl-C ends with one line ``munin: interrupted: <what was saved and how to go on>``, exit 130;
- ``--version``; ``--install-completion`` / ``--show-completion`` for the shell.
"""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from typer.core import TyperGroup

from munin_cli import __version__
from munin_cli.context import Context
from munin_cli.errors import MuninError

#: global options that may come after the command too (moved to the front before parsing)
GLOBAL_VALUE_OPTIONS = ("--data-dir", "--reports-dir")
GLOBAL_FLAGS = ("--quiet",)


class _Interrupted(Exception):
    """Ctrl-C on its way out of click (typer turns a KeyboardInterrupt into a silent exit 130)."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


def hoist_global_options(args: list[str]) -> list[str]:
    """Move the global options found after the command to the front (up to a ``--``), so that
    ``munin validate --data-dir X ...`` means ``munin --data-dir X validate ...``."""
    args = list(args)
    front: list[str] = []
    rest: list[str] = []
    i = 0
    while i < len(args):
        a = args[i]
        if a == "--":
            rest += args[i:]
            break
        name = a.split("=", 1)[0]
        if name in GLOBAL_VALUE_OPTIONS:
            if "=" in a:
                front.append(a)
            elif i + 1 < len(args):
                front += [a, args[i + 1]]
                i += 1
            else:
                front.append(a)  # click says the value is missing
        elif a in GLOBAL_FLAGS:
            front.append(a)
        else:
            rest.append(a)
        i += 1
    return front + rest


class RootGroup(TyperGroup):
    """The root command: global options anywhere; Ctrl-C keeps its message."""

    def parse_args(self, ctx, args):
        return super().parse_args(ctx, hoist_global_options(args))

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:
            raise _Interrupted(str(exc).strip()) from None


app = typer.Typer(
    cls=RootGroup,
    name="munin",
    help=(
        "Friction identification, observer design, admittance control and validation for "
        "the Munin planar parallel haptic master. Runs on the built-in simulator unless a "
        "hardware device (udp://HOST:PORT) is given. The global options --data-dir, "
        "--reports-dir and --quiet go before or after the command."
    ),
    no_args_is_help=True,
    add_completion=True,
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
    "munin_cli.commands.limits", "munin_cli.commands.designs",
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"munin {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    data_dir: Annotated[
        Path, typer.Option("--data-dir", envvar="MUNIN_DATA_DIR", show_envvar=True,
                           help="Folder for runs, friction tables, observers, campaigns.")
    ] = Path("data"),
    reports_dir: Annotated[
        Path, typer.Option("--reports-dir", envvar="MUNIN_REPORTS_DIR", show_envvar=True, help="Folder for generated reports.")
    ] = Path("reports"),
    quiet: Annotated[
        bool, typer.Option("--quiet", help="Progress as plain lines on stderr, not a live bar (a log file, a slow terminal).")
    ] = False,
    version: Annotated[
        Optional[bool], typer.Option("--version", callback=_version, is_eager=True, help="Print munin's version and exit.")
    ] = None,
) -> None:
    from munin_cli import progress

    progress.configure(quiet=quiet)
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


def _plain_flags(cmd) -> None:
    """Help without a ``<bool>`` type after flags (``--force``, ``--yes``): a flag takes no
    value, so the help says nothing after its name."""
    params = list(getattr(cmd, "params", []))
    try:  # --help is made (and cached) on first use: make it now
        from typer._click.core import Context as _ClickContext

        ho = cmd.get_help_option(_ClickContext(cmd, info_name=cmd.name))
        if ho is not None:
            params.append(ho)
    except Exception:  # pragma: no cover - another click: --help keeps its look
        pass
    rich = _rich_help()
    if rich:
        cmd.help = _help_text(cmd.help)
    for p in params:
        if getattr(p, "is_flag", False) and getattr(p, "metavar", None) is None:
            p.metavar = ""
        if rich and isinstance(getattr(p, "help", None), str):
            p.help = _escape_markup(p.help)
    for sub in getattr(cmd, "commands", {}).values():
        _plain_flags(sub)


def _rich_help() -> bool:
    """Whether typer renders the help with rich markup (its default when rich is there)."""
    try:
        import typer.core as tc

        return bool(getattr(tc, "HAS_RICH", False)) and getattr(tc, "DEFAULT_MARKUP_MODE", None) == "rich"
    except Exception:  # pragma: no cover - another typer
        return False


_MARKUP_TAG = re.compile(r"(\\*)(\[[a-z#/@][^[]*?])")


def _escape_markup(text: str) -> str:
    """The help texts are plain text: a bracketed word such as ``[kg]``, ``[plan]`` or
    ``.[cluster]`` would be read as rich markup and vanish (rich.markup.escape's rule)."""
    out = _MARKUP_TAG.sub(lambda m: f"{m.group(1)}{m.group(1)}\\{m.group(2)}", text)
    return out + "\\" if out.endswith("\\") and not out.endswith("\\\\") else out


def _help_text(text):
    """A command's help as typer's rich mode shows it: markup escaped, and the first
    paragraph (the line in a group's command list) one line, as plain click would wrap it
    (rich mode keeps the docstring's line breaks: "store them as the active / observer")."""
    if not isinstance(text, str) or not text:
        return text
    import inspect

    first, sep, rest = inspect.cleandoc(text).partition("\n\n")
    if not first.startswith("\b"):
        first = " ".join(first.split("\n"))
    return _escape_markup(first + sep + rest)


_TYPE_WORDS = {"float": "a number", "integer": "an integer", "int": "an integer", "boolean": "true or false",
               "path": "a path", "text": "text", "str": "text"}


def _typed_value(argv: list[str], opts) -> str | None:
    """The value the user typed for an option (``--opt VALUE`` or ``--opt=VALUE``)."""
    for i, a in enumerate(argv):
        for o in opts:
            if a == o and i + 1 < len(argv):
                return argv[i + 1]
            if a.startswith(o + "="):
                return a[len(o) + 1:]
    return None


def _param_type(p) -> tuple[str, tuple]:
    """``(type name, choices)`` of a click parameter (typer 0.2x and click both)."""
    if hasattr(p, "bare_type"):
        desc = getattr(p, "type_descriptor", None)
        return p.bare_type(), tuple(getattr(desc, "choices", None) or ())
    t = getattr(p, "type", None)
    return getattr(t, "name", "") or "", tuple(getattr(t, "choices", None) or ())


def usage_error_line(exc, argv: list[str]) -> str:
    """One line for a click usage error, naming the option or command and what was typed."""
    cx = _click_exceptions()
    ctx = getattr(exc, "ctx", None)
    where = ctx.command_path if ctx is not None else "munin"
    hint = f" (see `{where} --help`)"
    lead = "" if where == "munin" else f"{where}: "
    p = getattr(exc, "param", None)
    if isinstance(exc, cx.BadParameter) and p is not None:
        opts = [o for o in getattr(p, "opts", []) if o.startswith("-")]
        name = opts[0] if opts else (getattr(p, "metavar", None) or (p.name or "").upper())
        if isinstance(exc, cx.MissingParameter):
            return f"{lead}{name}: required, not given{hint}"
        typed = _typed_value(argv, opts) if opts else None
        tname, choices = _param_type(p)
        expected = ("one of " + ", ".join(map(str, choices))) if choices else _TYPE_WORDS.get(tname.lower(), "")
        if expected and typed is not None:
            return f"{name}: expected {expected}, got {typed!r}{hint}"
        msg = re.sub(r"^Invalid value for '[^']*':\s*", "", exc.format_message())
        return f"{name}: {msg}" + (f", got {typed!r}" if typed is not None else "") + hint
    msg = " ".join(line.strip() for line in exc.format_message().splitlines() if line.strip())
    if msg.startswith("No such command"):
        msg = "n" + msg[1:].rstrip(".")
        if ctx is not None and hasattr(ctx.command, "list_commands"):
            msg += f" (commands: {', '.join(ctx.command.list_commands(ctx))})"
        return f"{lead}{msg}"
    m = re.match(r"Option '([^']+)' requires an? (argument|value)", msg)
    if m:
        return f"{m.group(1)}: expected a value after it{hint}"
    return f"{lead}{msg}{hint}"


def _one_line(text: str) -> str:
    msg = "; ".join(line.strip() for line in str(text).splitlines() if line.strip())
    return _NUMPY_REPR.sub(r"\2", msg)  # np.float64(0.5) -> 0.5: users see numbers, not reprs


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
    args = list(sys.argv[1:] if argv is None else argv)
    from munin_cli import progress

    progress.configure(quiet=False)
    try:
        cmd = typer.main.get_command(app)
        _plain_flags(cmd)
        rv = cmd.main(args=args, prog_name="munin", standalone_mode=False)
    except MuninError as exc:
        print(f"munin: error: {_one_line(str(exc))}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except OSError as exc:  # a file operation the OS refused (full disk, read-only, ...): exit 1, one line
        print(f"munin: error: {_os_error_line(exc)}", file=sys.stderr)
        sys.exit(1)
    except _Interrupted as exc:
        print(f"munin: interrupted{': ' + _one_line(exc.message) if exc.message else ''}", file=sys.stderr, flush=True)
        sys.exit(130)
    except (KeyboardInterrupt, typer.Abort) as exc:
        said = str(exc).strip() if isinstance(exc, KeyboardInterrupt) else ""
        print(f"munin: interrupted{': ' + _one_line(said) if said else ''}", file=sys.stderr, flush=True)
        sys.exit(130)
    except cx.ClickException as exc:  # usage errors: unknown option, missing value, bad value, ...
        if type(exc).__name__ == "NoArgsIsHelpError":  # `munin model`: the group's help
            exc.show()
            sys.exit(exc.exit_code)
        print(f"munin: error: {usage_error_line(exc, args)}", file=sys.stderr)
        sys.exit(exc.exit_code)
    sys.exit(rv if isinstance(rv, int) and not isinstance(rv, bool) else 0)

