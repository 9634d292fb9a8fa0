"""Options and helpers shared by the command modules (thin CLI layer only)."""

from __future__ import annotations

import json
import math
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer

from munin_cli.context import Context
from munin_cli.errors import InputError
from munin_cli.model.params import Device, load_device

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DEVICE_NAME = "munin.toml"

DeviceOption = Annotated[
    str,
    typer.Option(
        "--device",
        help=(
            "Which device: 'sim' (the simulated Munin of the default device file), a device "
            "file PATH (simulated), or udp://HOST:PORT (hardware; device file from --device-file)."
        ),
    ),
]
DeviceFileOption = Annotated[
    Optional[Path],
    typer.Option("--device-file", help="Device file: the device's model, limits and safety settings (default: the Munin's, data/devices/munin.toml)."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout instead of the text (progress and warnings stay on stderr).")]

from munin_cli.jobs.checks import DEFAULT_PROFILE  # noqa: E402  (one default for every command)

ProfileOption = Annotated[
    str,
    typer.Option(
        "--profile",
        help="Simulator truth profile: realistic (friction, stiction, quantization, noise), ideal (none of those) or "
        "cable-replaced (realistic, joint 2's transmission cable replaced).",
    ),
]


@dataclass(frozen=True)
class DeviceSpec:
    """A resolved ``--device``: the backend and the device parameters."""

    backend: str  # "sim" or "udp"
    params: Device
    host: str = ""
    port: int = 0

    @property
    def is_hardware(self) -> bool:
        return self.backend == "udp"


@contextmanager
def options(**field_options: str):
    """``with options(md="--md", duration_s="--duration"):`` around a command's body: an
    :class:`InputError` about one of these fields (raised below the CLI, naming the value) is
    re-raised naming the option the user typed."""
    try:
        yield
    except InputError as exc:
        f = getattr(exc, "field", None)
        if f is None:  # a field with capitals (floor_Nm) is not found by errors.InputError
            import re

            m = re.match(r"^([A-Za-z][A-Za-z0-9_]*): ", str(exc))
            f = m.group(1) if m else None
        if f in field_options:
            msg = str(exc)
            rest = msg[len(f):] if msg.startswith(f) else f": {msg}"
            raise InputError(field_options[f] + rest) from None
        raise


def with_options(**field_options: str):
    """Decorator form of :func:`options` for a command function (under ``@app.command``)."""
    import functools

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            with options(**field_options):
                return fn(*args, **kwargs)

        return wrapper

    return deco


WorkersOption = Annotated[
    Optional[int],
    typer.Option("--workers", help="Simulator runs in parallel on this many local processes (default: the number of cores; 1: in this process)."),
]
SchedulerOption = Annotated[
    Optional[str],
    typer.Option("--scheduler", help="Run the simulator runs on a Dask cluster, tcp://HOST:PORT (needs pip install -e '.[cluster]')."),
]


#: the options of the commands that run the device, by the field their values go to
RUN_OPTIONS = dict(profile="--profile", seed="--seed", tag="--tag", device="--device", yes="--yes", duration_s="--duration",
                   repeats="--repeats", workers="--workers", scheduler="--scheduler")


def ctx_obj(ctx: typer.Context) -> Context:
    obj = ctx.find_root().obj
    if obj is None:
        return Context(data_dir=Path("data"), reports_dir=Path("reports"))
    return obj


def default_device_file(context: Context | None = None) -> Path:
    """``<data-dir>/devices/munin.toml`` if present, else the one in the checkout."""
    if context is not None:
        cand = context.data_dir / "devices" / DEFAULT_DEVICE_NAME
        if cand.exists():
            return cand
    cand = Path("data/devices") / DEFAULT_DEVICE_NAME
    if cand.exists():
        return cand
    return REPO_ROOT / "data" / "devices" / DEFAULT_DEVICE_NAME


def existing_file(path: Path | None, option: str, what: str = "file") -> Path | None:
    """``path`` if it is a file, else InputError naming the option and the path as typed."""
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        why = "a folder, not a file" if p.is_dir() else "no such file"
        raise InputError(f"{option}: {str(path)!r}: {why} (expected a {what})")
    return p


def check_tag(tag: str | None, option: str = "--tag") -> str | None:
    """A tag the user typed for run and report ids: letters, digits, '-' or '_' (refused
    here, never rewritten)."""
    if tag and not all((c.isascii() and c.isalnum()) or c in "-_" for c in tag):
        raise InputError(f"{option}: expected letters, digits, '-' or '_', got {tag!r}")
    return tag


def parse_udp_url(device: str, option: str = "--device") -> tuple[str, int]:
    """``udp://HOST:PORT`` -> ``(HOST, PORT)``, or the one-line InputError naming ``option``."""
    host, sep, port_text = device[len("udp://"):].rpartition(":") if device.startswith("udp://") else ("", "", "")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise InputError(f"{option}: expected udp://HOST:PORT with a port 1..65535, got {device!r}")
    return host, int(port_text)


def resolve_device(device: str, device_file: Path | None = None, context: Context | None = None) -> DeviceSpec:
    """Parse ``--device`` (sim | PATH | udp://HOST:PORT) and load the device file."""
    expected = "sim, a device file PATH or udp://HOST:PORT"
    if "://" in device and not device.startswith("udp://"):
        raise InputError(f"--device: expected {expected}, got {device!r} (the hardware speaks UDP only)")
    existing_file(device_file, "--device-file", "device file (TOML)")
    if device not in ("sim",) and not device.startswith("udp://"):
        existing_file(Path(device), "--device", f"device file (TOML); or {expected}")
    if device.startswith("udp://"):
        host, port = parse_udp_url(device)
        params = load_device(device_file or default_device_file(context))
        return DeviceSpec(backend="udp", params=params, host=host, port=port)
    if device_file is not None and device != "sim":
        raise InputError("--device-file: give either --device PATH or --device-file PATH, not both")
    path = device_file if device == "sim" and device_file else (default_device_file(context) if device == "sim" else Path(device))
    return DeviceSpec(backend="sim", params=load_device(path))


def parse_vector(text: str, n: int, option: str, *, names: str = "") -> np.ndarray:
    """``"a,b,c"`` -> float array of length n, or InputError naming the option."""
    parts = [s.strip() for s in text.split(",")]
    what = names or f"{n} comma-separated numbers"
    if len(parts) != n:
        raise InputError(f"{option}: expected {what}, got {text!r}")
    try:
        vals = [float(s) for s in parts]
    except ValueError:
        raise InputError(f"{option}: expected {what}, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise InputError(f"{option}: expected finite numbers, got {text!r}")
    return np.array(vals)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def print_json(obj: Any) -> None:
    """Print one JSON object on one line (the last line of a ``--json`` command)."""
    sys.stdout.write(json.dumps(_jsonable(obj)) + "\n")
    sys.stdout.flush()


def given_options(ctx, params: dict) -> list[str]:
    """The options of ``params`` (``{parameter name: option}``) the user typed (on the command
    line or through the environment), not left at their defaults."""
    out = []
    for param, opt in params.items():
        src = ctx.get_parameter_source(param)  # (click's enum; typer vendors click, so compared by name)
        if getattr(src, "name", "") in ("COMMANDLINE", "ENVIRONMENT"):
            out.append(opt)
    return out


def executor_for(spec, workers: int | None, scheduler: str | None):
    """:func:`munin_cli.engine.make_executor` for the simulator's runs; on a hardware device no
    executor at all (its runs are made here, one at a time: --workers and --scheduler are
    ignored, as :func:`warn_simulator_only` says, and no Dask scheduler is connected to)."""
    import contextlib

    from munin_cli.engine import make_executor

    if spec.is_hardware:
        return contextlib.nullcontext(None)
    return make_executor(workers, scheduler)


def warn_simulator_only(ctx, spec, params: dict) -> None:
    """On a hardware device, one warning naming the simulator-only options of ``params`` the
    user gave (the truth profile, the seed, the process pool: nothing on the device uses them)."""
    if not spec.is_hardware:
        return
    given = given_options(ctx, params)
    if given:
        from munin_cli.errors import warn

        warn(f"{', '.join(given)}: {'go' if len(given) > 1 else 'goes'} with the simulator; ignored on udp://{spec.host}:{spec.port} "
             "(hardware runs are made here, one at a time, on the device itself)")
