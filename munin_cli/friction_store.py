"""Identified friction tables on disk, one of them active.

Layout under ``<data-dir>/friction/`` (``Context.friction_dir``)::

    <table-id>/table.parquet    one row per joint and velocity: joint, velocity_rad_s,
                                torque_Nm (mean over runs), spread_Nm (std across runs, ddof=1),
                                range_Nm, n_runs, true_torque_Nm (simulator), kept, ...
    <table-id>/points.parquet   one row per run, joint and velocity (the per-run means)
    <table-id>/meta.toml        device, date, tag, source runs, spread definition, the
                                near-zero criterion with its numbers, the fit with 95 % CIs
    active                      one line: the id of the active table

``<table-id>`` = ``<UTC yyyymmddThhmmssZ>-friction-<tag>`` (a ``-2``... suffix on a clash).
Writes go through a hidden temporary name and an atomic rename, so a reader never sees half a
table. Controllers take the lookup as :attr:`StoredTable.table` (a
:class:`munin_cli.model.friction.FrictionTable`) from :func:`load_active` or :func:`load`.
"""

from __future__ import annotations

import datetime as _dt
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import pandas as pd

from munin_cli.errors import InputError
from munin_cli.model.friction import FrictionTable

TABLE_FILE = "table.parquet"
POINTS_FILE = "points.parquet"
META_FILE = "meta.toml"
ACTIVE_FILE = "active"


@dataclass
class StoredTable:
    """One friction table folder: its id, path, metadata, rows and (lazily) the lookup."""

    id: str
    path: Path
    meta: dict[str, Any]
    rows: pd.DataFrame
    points: pd.DataFrame | None = None
    active: bool = False
    _lookup: FrictionTable | None = field(default=None, repr=False)

    @property
    def table(self) -> FrictionTable:
        """The lookup the controller uses (kept rows only)."""
        if self._lookup is None:
            try:
                self._lookup = FrictionTable.from_frame(self.rows)
            except ValueError as exc:
                raise InputError(f"{self.path / TABLE_FILE}: not a usable friction table ({exc})") from None
        return self._lookup

    @property
    def joints(self) -> tuple[int, ...]:
        return tuple(int(j) for j in self.meta.get("joints", sorted(self.rows.joint.unique())))


def _write_atomic(path: Path, data: bytes, what: str = "writing the friction store") -> None:
    """Unique exclusive temporary file (never through a link), fsync, rename (logs.write_atomic)."""
    from munin_cli.logs import write_atomic

    write_atomic(path, data, what=what)


def _read_meta(path: Path) -> dict:
    from munin_cli.logs import read_toml_file

    return read_toml_file(path, "friction table metadata file")


def _parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


def _check_tag(tag: str) -> None:
    if tag and not all(c.isalnum() or c in "-_" for c in tag):
        raise InputError(f"tag: expected letters, digits, '-' or '_', got {tag!r}")


def new_table_id(friction_dir: Path, tag: str, when: _dt.datetime) -> str:
    _check_tag(tag)
    base = f"{when.strftime('%Y%m%dT%H%M%SZ')}-friction" + (f"-{tag}" if tag else "")
    tid, n = base, 1
    while (friction_dir / tid).exists():
        n += 1
        tid = f"{base}-{n}"
    return tid


def save_table(
    friction_dir: str | Path,
    rows: pd.DataFrame,
    meta: Mapping[str, Any],
    *,
    points: pd.DataFrame | None = None,
    tag: str = "",
    when: _dt.datetime | None = None,
) -> StoredTable:
    """Write a new table folder (rows, per-run points, meta) and return it (not activated).

    ``rows`` needs at least ``joint, velocity_rad_s, torque_Nm, spread_Nm, kept``; the lookup
    is built from it first, so an unusable table is refused before anything is written.
    """
    from munin_cli.logs import dumps_toml

    for col in ("joint", "velocity_rad_s", "torque_Nm", "spread_Nm", "kept"):
        if col not in rows.columns:
            raise InputError(f"friction table: missing column {col!r}")
    lookup = FrictionTable.from_frame(rows)
    friction_dir = Path(friction_dir)
    from munin_cli.logs import check_writable_dir

    check_writable_dir(friction_dir, "friction tables folder")
    when = when or _dt.datetime.now(_dt.timezone.utc)
    # claim the id by creating its (empty) folder: two commands in the same second get two ids
    tid = new_table_id(friction_dir, tag, when)
    base, n = tid, 1
    while True:
        try:
            (friction_dir / tid).mkdir()
            break
        except FileExistsError:
            n += 1
            tid = f"{base}-{n}"
    path = friction_dir / tid
    import tempfile

    import shutil

    from munin_cli.errors import DiskError
    from munin_cli.logs import fsync_dir

    full_meta = {
        "table_id": tid,
        "created_utc": when.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "tag": tag,
        **dict(meta),
    }
    tmpdir = None
    try:
        # a fresh folder only this process knows (mkdtemp: exclusive, mode 0700 until renamed)
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{tid}.", suffix=".tmp", dir=friction_dir))
        _write_atomic(tmpdir / TABLE_FILE, _parquet_bytes(rows.reset_index(drop=True)))
        if points is not None:
            _write_atomic(tmpdir / POINTS_FILE, _parquet_bytes(points.reset_index(drop=True)))
        _write_atomic(tmpdir / META_FILE, dumps_toml(full_meta).encode("utf-8"))
        os.chmod(tmpdir, 0o755)
        os.replace(tmpdir, path)  # onto the claimed empty folder: the table appears complete
        tmpdir = None
        fsync_dir(friction_dir)
    except OSError as exc:
        if not isinstance(exc, DiskError):
            exc = DiskError("writing the friction table", getattr(exc, "filename", None) or path, exc)
        raise exc from None
    finally:
        if tmpdir is not None:
            shutil.rmtree(tmpdir, ignore_errors=True)
            try:
                path.rmdir()  # the claimed id, still empty
            except OSError:
                pass
    return StoredTable(tid, path, _read_meta(path / META_FILE), rows.reset_index(drop=True), points, False, lookup)


def active_id(friction_dir: str | Path) -> str | None:
    """The id in the ``active`` marker, or None."""
    from munin_cli.logs import read_text_file

    f = Path(friction_dir) / ACTIVE_FILE
    if not f.exists() and not f.is_symlink():
        return None
    text = read_text_file(f, "active friction table marker").strip()
    if text and not all(c.isalnum() and c.isascii() or c in "-_" for c in text):
        raise InputError(f"{f}: expected a friction table id, got {text[:80]!r}")
    return text or None


def _resolve(friction_dir: Path, ref: str | Path) -> Path:
    p = Path(ref)
    if (p / TABLE_FILE).is_file() and (p / META_FILE).is_file():
        return p
    cand = friction_dir / str(ref)
    if (cand / TABLE_FILE).is_file():
        return cand
    if friction_dir.is_dir():
        matches = sorted(d for d in friction_dir.iterdir() if d.name.startswith(str(ref)) and (d / TABLE_FILE).is_file())
        if len(matches) == 1:
            return matches[0]
        if len(matches) > 1:
            raise InputError(f"friction table {str(ref)!r}: matches {len(matches)} tables in {friction_dir}; give more of the id")
    raise InputError(f"friction table {str(ref)!r}: no table folder (with {TABLE_FILE}) here or in {friction_dir}")


def load(friction_dir: str | Path, ref: str | Path) -> StoredTable:
    """A table by id, unique id prefix, or folder path (InputError if none or ambiguous)."""
    friction_dir = Path(friction_dir)
    path = _resolve(friction_dir, ref)
    meta = _read_meta(path / META_FILE)
    try:
        rows = pd.read_parquet(path / TABLE_FILE)
        points = pd.read_parquet(path / POINTS_FILE) if (path / POINTS_FILE).is_file() else None
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise InputError(f"{path / TABLE_FILE}: not readable ({exc})") from None
    tid = str(meta.get("table_id", path.name))
    act = active_id(path.parent) == path.name
    return StoredTable(tid, path, meta, rows, points, act)


def load_active(friction_dir: str | Path) -> StoredTable:
    """The active table (InputError naming the folder if there is none)."""
    friction_dir = Path(friction_dir)
    tid = active_id(friction_dir)
    if tid is None:
        raise InputError(
            f"{friction_dir / ACTIVE_FILE}: no active friction table (run munin identify-friction, or munin friction activate ID)"
        )
    if not (friction_dir / tid / TABLE_FILE).is_file():
        raise InputError(f"{friction_dir / ACTIVE_FILE}: names {tid!r}, which is not a table folder in {friction_dir}")
    return load(friction_dir, friction_dir / tid)


def activate(friction_dir: str | Path, ref: str | Path) -> StoredTable:
    """Make a table the active one (it must load and give a usable lookup first)."""
    friction_dir = Path(friction_dir)
    st = load(friction_dir, ref)
    st.table  # refuse an unusable table before activating it
    if st.path.parent.resolve() != friction_dir.resolve():
        raise InputError(f"friction table {str(ref)!r}: only tables inside {friction_dir} can be activated")
    _write_atomic(friction_dir / ACTIVE_FILE, (st.path.name + "\n").encode(), what="writing the active friction table marker")
    st.active = True
    return st


def deactivate(friction_dir: str | Path) -> None:
    """Make no table the active one (remove the ``active`` marker; the tables stay)."""
    from munin_cli.errors import DiskError
    from munin_cli.logs import fsync_dir

    friction_dir = Path(friction_dir)
    try:
        (friction_dir / ACTIVE_FILE).unlink(missing_ok=True)
    except OSError as exc:
        raise DiskError("removing the active friction table marker", friction_dir / ACTIVE_FILE, exc) from None
    fsync_dir(friction_dir)


def list_tables(friction_dir: str | Path) -> list[dict[str, Any]]:
    """One dict per table folder (sorted by id): id, path, created_utc, device, tag, profile,
    joints, n_runs, active."""
    friction_dir = Path(friction_dir)
    if not friction_dir.is_dir():
        return []
    from munin_cli.errors import warn

    try:
        act = active_id(friction_dir)
    except InputError as exc:
        warn(f"{exc}; no table is shown as active")
        act = None
    out = []
    for d in sorted(friction_dir.iterdir()):
        if d.name.startswith(".") or not (d / TABLE_FILE).is_file():
            continue
        try:
            meta = _read_meta(d / META_FILE)
        except InputError as exc:
            warn(f"{exc}; listed without its metadata")
            meta = {}
        dev = meta.get("device", {})
        out.append(
            {
                "id": d.name,
                "path": str(d),
                "created_utc": meta.get("created_utc", ""),
                "device": dev.get("name", "?") if isinstance(dev, dict) else str(dev),
                "tag": meta.get("tag", ""),
                "profile": meta.get("profile", ""),
                "joints": meta.get("joints", []),
                "n_runs": meta.get("n_runs", 0),
                "active": d.name == act,
            }
        )
    return out
