"""Observer files under ``<data-dir>/observers/``: one TOML file per design, one of them active.

``<data-dir>/observers/<name>.toml`` holds the design inputs (frequencies, damping ratios,
filter), the gains, the filter coefficients (descending powers of z) and the device it was
designed for; ``<data-dir>/observers/ACTIVE`` names the active one (the one controllers use
unless told otherwise). Without any observer file, controllers use the thesis' design
computed on the spot (:func:`load_active` with ``default_if_missing``).
"""

from __future__ import annotations

import math
import re
from datetime import datetime, timezone
from pathlib import Path

from munin_cli.control.filters import FilterDesign
from munin_cli.control.observer import ESTIMATORS, FILTER_MODES, LAWS, ObserverDesign, design_observer
from munin_cli.errors import InputError

ACTIVE_FILE = "ACTIVE"
#: the thesis' design by name, with no observer file (compare-designs, explore-limits, limits files)
THESIS_DEFAULT = "thesis-default"
#: where the thesis' design comes from when no observer file is used (run.toml, reports)
THESIS_DEFAULT_SOURCE = "thesis defaults (no observer file)"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def thesis_default(sample_time_s: float) -> tuple[ObserverDesign, str]:
    """The thesis' design (no observer file) and where it came from."""
    return design_observer(sample_time_s, name=THESIS_DEFAULT), THESIS_DEFAULT_SOURCE


def store_name(observers_dir: str | Path, name: str) -> str:
    """The store's name of a design name given by a user: ``""`` (the thesis' design, no
    file) for :data:`THESIS_DEFAULT`, always. The name is reserved (:func:`check_new_name`);
    an observer file of that name, made before it was, is not used in its place: a warning
    says so and how to use the file."""
    if name != THESIS_DEFAULT:
        return name
    f = Path(observers_dir) / f"{name}.toml"
    if f.is_file():
        from munin_cli.errors import warn

        warn(f"{f}: not used: {THESIS_DEFAULT} is the thesis' design (the name is reserved); to use this observer file, "
             f"rename it (e.g. to {Path(observers_dir) / 'thesis-default-file.toml'}) and give that name")
    return ""


def check_name(name: str) -> str:
    if not _NAME_RE.match(name) or name.endswith(".toml"):
        raise InputError(f"name: expected letters, digits, '_', '-', '.' (at most 64, no '.toml') instead of {name!r}")
    return name


def check_new_name(name: str) -> str:
    """:func:`check_name` of the name of an observer file to be written: never
    :data:`THESIS_DEFAULT` (the thesis' design, which no file replaces)."""
    check_name(name)
    if name == THESIS_DEFAULT:
        raise InputError(f"name: expected another name than {THESIS_DEFAULT!r}, reserved for the thesis' design (no observer file)")
    return name


def default_name(now: datetime | None = None) -> str:
    now = now or datetime.now(timezone.utc)
    return now.strftime("obs-%Y%m%dT%H%M%SZ")


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(e) for e in v) + "]"
    raise TypeError(type(v))


def to_toml(design: ObserverDesign, *, device_name: str = "", device_sha256: str = "", created: str = "") -> str:
    d = design.to_dict()
    lines = [
        "# Observer gains and force-estimate filter (munin place-observer).",
        "# L_pdot [1/s] corrects the velocity, L_pddot [1/s^2] the acceleration (theta, x, y);",
        "# filter_b / filter_a: filter B in descending powers of z.",
        f"name = {_fmt(d['name'])}",
        f"created = {_fmt(created)}",
        f"device = {_fmt(device_name)}",
        f"device_sha256 = {_fmt(device_sha256)}",
        f"sample_time_s = {_fmt(d['sample_time_s'])}",
        f"natural_frequency_hz = {_fmt(d['natural_frequency_hz'])}",
        f"damping_ratio = {_fmt(d['damping_ratio'])}",
        f"L_pdot = {_fmt(d['L_pdot'])}",
        f"L_pddot = {_fmt(d['L_pddot'])}",
        f"filter_hz = {_fmt(d['filter_hz'])}",
        f"filter_zeta = {_fmt(d['filter_zeta'])}",
        f"filter_b = {_fmt(d['filter_b'])}",
        f"filter_a = {_fmt(d['filter_a'])}",
        f"filter_mode = {_fmt(d['filter_mode'])}",
        "# force estimator (thesis, momentum, kalman) and admittance law (thesis = eq 5-4, virtual)",
        f"estimator = {_fmt(d['estimator'])}",
        f"law = {_fmt(d['law'])}",
    ]
    for table in ("estimator_params", "law_params"):
        if d[table]:
            lines.append(f"[{table}]")
            lines.extend(f"{k} = {_fmt(v)}" for k, v in d[table].items())
    return "\n".join(lines) + "\n"


def save(observers_dir: Path, design: ObserverDesign, *, activate: bool = True, device=None, replace: bool = False) -> Path:
    """Write ``<observers_dir>/<name>.toml`` (and mark it active). Returns the path. An
    observer of that name is never overwritten unless ``replace`` (runs name observers by name)."""
    name = check_new_name(design.name or default_name())
    observers_dir.mkdir(parents=True, exist_ok=True)
    path = observers_dir / f"{name}.toml"
    if path.exists() and not replace:
        raise InputError(f"name: an observer {name!r} exists already ({path}); choose another name")
    text = to_toml(
        design,
        device_name=getattr(device, "name", "") if device is not None else "",
        device_sha256=getattr(device, "sha256", "") if device is not None else "",
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
    )
    from munin_cli.logs import write_atomic

    write_atomic(path, text.encode("utf-8"), what="writing the observer file")
    if activate:
        set_active(observers_dir, name)
    return path


def set_active(observers_dir: Path, name: str) -> None:
    check_name(name)
    if not (observers_dir / f"{name}.toml").exists():
        raise InputError(f"{observers_dir / (name + '.toml')}: observer file not found")
    from munin_cli.logs import write_atomic

    write_atomic(observers_dir / ACTIVE_FILE, (name + "\n").encode("utf-8"), what="writing the active observer marker")


def clear_active(observers_dir: Path) -> None:
    """Make no observer the active one (controllers then use the thesis defaults); the files stay."""
    from munin_cli.errors import DiskError
    from munin_cli.logs import fsync_dir

    f = Path(observers_dir) / ACTIVE_FILE
    try:
        f.unlink(missing_ok=True)
    except OSError as exc:
        raise DiskError("removing the active observer marker", f, exc) from None
    fsync_dir(Path(observers_dir))


def active_name(observers_dir: Path) -> str | None:
    from munin_cli.logs import read_text_file

    f = Path(observers_dir) / ACTIVE_FILE
    if not f.exists() and not f.is_symlink():
        return None
    name = read_text_file(f, "active observer marker").strip()
    if name:
        try:
            check_name(name)
        except InputError:
            raise InputError(f"{f}: expected an observer name, got {name[:80]!r}") from None
    return name or None


def active_existing(observers_dir: Path) -> str | None:
    """:func:`active_name`, whose file must be there: a marker naming a missing observer is an
    InputError saying it is the active one and how to fix it (never a silent "thesis defaults")."""
    name = active_name(observers_dir)
    if name is not None and not (Path(observers_dir) / f"{name}.toml").is_file():
        marker = Path(observers_dir) / ACTIVE_FILE
        raise InputError(f"{marker}: names the active observer {name!r}, which has no file {Path(observers_dir) / (name + '.toml')}; "
                         f"place one with `munin place-observer` (it becomes the active one), or write the name of another "
                         f"observer of {observers_dir} in {marker}")
    return name


def list_names(observers_dir: Path) -> list[str]:
    if not observers_dir.is_dir():
        return []
    return sorted(p.stem for p in observers_dir.glob("*.toml"))


def _vec(data, key, n, path):
    v = data.get(key)
    if not isinstance(v, list) or len(v) != n or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
        raise InputError(f"{path}: key '{key}': expected a list of {n} numbers, got {v!r}")
    if any(not math.isfinite(float(e)) for e in v):
        raise InputError(f"{path}: key '{key}': expected finite numbers, got {v!r}")
    return tuple(float(e) for e in v)


def _num(data, key, path, positive=True):
    v = data.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or (positive and not v > 0):
        raise InputError(f"{path}: key '{key}': expected a number > 0, got {v!r}")
    return float(v)


def _within(path, key, values, rng) -> None:
    for v in values:
        if not rng.ok(float(v)):
            raise InputError(f"{path}: key '{key}': expected {rng.text()} (docs/limits.md), got {v!r}")


def load(path: Path) -> ObserverDesign:
    """Read and validate one observer file."""
    path = Path(path)
    from munin_cli.logs import read_toml_file

    data = read_toml_file(path, "observer file")
    from munin_cli.limits import DEVICE, PROTOCOL, Range

    Ts = _num(data, "sample_time_s", path)
    _within(path, "sample_time_s", [Ts], DEVICE["sample_time"])
    nyq = Range(0.0, 0.5 / Ts, f"Hz (below the Nyquist frequency of {Ts:g} s)", lo_open=True)
    l1 = _vec(data, "L_pdot", 3, path)
    l2 = _vec(data, "L_pddot", 3, path)
    if any(v <= 0 for v in l1 + l2):
        raise InputError(f"{path}: keys 'L_pdot', 'L_pddot': expected gains > 0")
    _within(path, "L_pdot", l1, Range(0.0, 1e9, "1/s", lo_open=True))
    _within(path, "L_pddot", l2, Range(0.0, 1e12, "1/s^2", lo_open=True))
    _within(path, "natural_frequency_hz", _vec(data, "natural_frequency_hz", 3, path), nyq)
    _within(path, "damping_ratio", _vec(data, "damping_ratio", 3, path), PROTOCOL["zeta"])
    b = _vec(data, "filter_b", 3, path)
    a = _vec(data, "filter_a", 3, path)
    _within(path, "filter_b", b, Range(-1e6, 1e6, ""))
    _within(path, "filter_a", a, Range(-1e6, 1e6, ""))
    if a[0] != 1.0:
        raise InputError(f"{path}: key 'filter_a': expected a[0] = 1, got {a[0]!r}")
    mode = data.get("filter_mode", "derivative")
    if mode not in FILTER_MODES:
        raise InputError(f"{path}: key 'filter_mode': expected one of {', '.join(FILTER_MODES)}, got {mode!r}")
    estimator = data.get("estimator", "thesis")
    if estimator not in ESTIMATORS:
        raise InputError(f"{path}: key 'estimator': expected one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    law = data.get("law", "thesis")
    if law not in LAWS:
        raise InputError(f"{path}: key 'law': expected one of {', '.join(LAWS)}, got {law!r}")
    tables = {}
    for table in ("estimator_params", "law_params"):
        t = data.get(table, {})
        if not isinstance(t, dict):
            raise InputError(f"{path}: [{table}]: expected a table, got {t!r}")
        out = {}
        for k, v in t.items():
            if (isinstance(v, list) and len(v) == 3 and all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in v)
                    and all(math.isfinite(float(e)) and abs(float(e)) <= 1e12 for e in v)):
                out[k] = tuple(float(e) for e in v)
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v)) and abs(float(v)) <= 1e12:
                out[k] = float(v)
            else:
                raise InputError(f"{path}: [{table}] key '{k}': expected a finite number or a list of 3 (|v| <= 1e12), got {v!r}")
        tables[table] = out
    from munin_cli.control.designs import check_params

    check_params(estimator, law, tables["estimator_params"], tables["law_params"], str(path), sample_time_s=Ts)
    if mode != "none":
        _within(path, "filter_hz", [_num(data, "filter_hz", path)], nyq)
        _within(path, "filter_zeta", [_num(data, "filter_zeta", path)], PROTOCOL["filter_zeta"])
    return ObserverDesign(
        natural_frequency_hz=_vec(data, "natural_frequency_hz", 3, path),  # type: ignore[arg-type]
        damping_ratio=_vec(data, "damping_ratio", 3, path),  # type: ignore[arg-type]
        L_pdot=l1,  # type: ignore[arg-type]
        L_pddot=l2,  # type: ignore[arg-type]
        filter=FilterDesign(
            natural_frequency_hz=_num(data, "filter_hz", path, positive=mode != "none"),
            damping_ratio=_num(data, "filter_zeta", path, positive=mode != "none"),
            sample_time_s=Ts,
            b=b,  # type: ignore[arg-type]
            a=a,  # type: ignore[arg-type]
        ),
        filter_mode=mode,
        name=str(data.get("name", path.stem)),
        estimator=estimator,
        law=law,
        params=tables["estimator_params"],
        law_params=tables["law_params"],
    )


def load_named(observers_dir: Path, name: str) -> ObserverDesign:
    check_name(name)
    return load(observers_dir / f"{name}.toml")


def load_active(observers_dir: Path, sample_time_s: float, *, default_if_missing: bool = True) -> tuple[ObserverDesign, str]:
    """The active observer and where it came from (its file, or "thesis defaults")."""
    name = active_existing(observers_dir)
    if name is None:
        if not default_if_missing:
            raise InputError(f"{observers_dir}: no active observer; run `munin place-observer`")
        return thesis_default(sample_time_s)
    path = observers_dir / f"{name}.toml"
    return load(path), str(path)
