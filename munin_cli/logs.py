"""Run folders: provenance in ``run.toml`` and samples as Parquet parts written while a run goes.

Layout (docs/logs.md documents every key and column)::

    data/runs/<run-id>/              <run-id> = <UTC yyyymmddThhmmssZ>-<protocol>-<tag>
        run.toml                     provenance, written at the start and rewritten at the end
        samples/part-000000.parquet  the samples, one part per 1000 ticks or 0.5 s wall time
        samples/part-000001.parquet
        ...

Crash safety: every file is first written under a hidden name (``.`` prefix, which pyarrow
datasets ignore) and then renamed atomically (``os.replace``), so at any moment the folder
holds only complete files. ``pandas.read_parquet(run_dir / "samples")`` reads a finished run
and every complete part of a killed one (only the part being buffered is lost, at most
``part_rows`` ticks or ``part_wall_s`` of wall time). The samples live in their own folder
because pyarrow would try to read ``run.toml`` as Parquet.

Rows are buffered in one preallocated float64 array (no per-tick DataFrame or dict); integer
and boolean columns are cast when a part is written (exact: counts stay far below 2**53).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import struct
import subprocess
import time
import tomllib
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from munin_cli.errors import InputError

SAMPLES_DIR = "samples"
RUN_FILE = "run.toml"
PART_ROWS = 1000
PART_WALL_S = 0.5
RUNNING = "running"


# ----------------------------------------------------------------------------- TOML
def _toml_key(k: str) -> str:
    k = str(k)
    if k and all(c.isalnum() or c in "-_" for c in k) and k.isascii():
        return k
    return _toml_str(k)


def _toml_str(s: str) -> str:
    # JSON string escapes are valid TOML basic-string escapes; DEL must be escaped too
    return json.dumps(str(s), ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, Path):
        return _toml_str(str(v))
    if isinstance(v, np.ndarray):
        return _toml_value(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, Mapping):
        items = [f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(data: Mapping[str, Any]) -> str:
    """A small TOML writer for run provenance: scalars, lists, nested tables (``None`` values
    are left out, TOML has no null). ``tomllib.loads(dumps_toml(d))`` gives ``d`` back."""
    lines: list[str] = []

    def emit(tbl: Mapping[str, Any], prefix: tuple[str, ...]) -> None:
        subs = []
        for k, v in tbl.items():
            if v is None:
                continue
            if isinstance(v, Mapping):
                subs.append((k, v))
            else:
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs:
            path = prefix + (str(k),)
            lines.append("")
            lines.append("[" + ".".join(_toml_key(p) for p in path) + "]")
            emit(v, path)

    emit(data, ())
    return "\n".join(lines).lstrip("\n") + "\n"


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a hidden temporary file and an atomic rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def write_run_toml(run_dir: Path, meta: Mapping[str, Any]) -> None:
    write_atomic(Path(run_dir) / RUN_FILE, dumps_toml(meta).encode("utf-8"))


# ----------------------------------------------------------------------------- provenance
def utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def utc_text(t: _dt.datetime) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def package_version() -> str:
    try:
        from munin_cli import __version__

        return str(__version__)
    except Exception:  # pragma: no cover
        return "unknown"


def git_revision() -> str:
    """``git rev-parse HEAD`` of the package's checkout, or "" (quietly) if there is none."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=2.0,
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 16), b""):
            h.update(chunk)
    return h.hexdigest()


def make_run_id(protocol: str, tag: str | None, when: _dt.datetime) -> str:
    """``<UTC yyyymmddThhmmssZ>-<protocol>-<tag>``; a 4-hex tag from time and pid if none."""
    for what, text in (("protocol", protocol), ("tag", tag or "")):
        if text and not all(c.isalnum() or c in "-_" for c in text):
            raise InputError(f"{what}: expected letters, digits, '-' or '_', got {text!r}")
    if not protocol:
        raise InputError("protocol: expected a non-empty name")
    if not tag:
        tag = hashlib.sha1(f"{time.time_ns()}-{os.getpid()}".encode()).hexdigest()[:4]
    return f"{when.strftime('%Y%m%dT%H%M%SZ')}-{protocol}-{tag}"


def new_run_dir(runs_dir: str | Path, protocol: str, tag: str | None = None, when: _dt.datetime | None = None) -> tuple[str, Path]:
    """Create ``runs_dir/<run-id>/samples`` and return (run_id, run_dir); a clash with an
    existing folder gets a ``-2``, ``-3``... suffix."""
    when = when or utc_now()
    run_id = make_run_id(protocol, tag, when)
    runs_dir = Path(runs_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    base, n = run_id, 1
    while True:
        run_dir = runs_dir / run_id
        try:
            run_dir.mkdir()
            break
        except FileExistsError:
            n += 1
            run_id = f"{base}-{n}"
    (run_dir / SAMPLES_DIR).mkdir()
    return run_id, run_dir


# ----------------------------------------------------------------------------- writer
_KINDS = {"f8": np.float64, "i8": np.int64, "bool": np.bool_}


class RunWriter:
    """Buffers rows in a preallocated array and writes Parquet parts atomically.

    ``columns``: sequence of ``(name, kind)`` with kind ``"f8"``, ``"i8"`` or ``"bool"``.
    ``append(row)`` takes one tuple of numbers in column order (bools and ints as numbers).
    ``meta`` is written to ``run.toml`` at once (``end_reason = "running"``) and again with
    the end fields by :meth:`close`.

    ``background=True`` writes the parts on one worker thread (double buffering: the loop
    fills the next buffer while the previous part is encoded; at most three buffers, after
    which ``append`` waits for the oldest write). Use it for real-time loops, where a part's
    encoding (about 1 ms per 1000 rows) must not delay a tick.

    An error of a background write (disk full, folder gone) is raised once, by the first of
    these calls after the write has failed: an ``append`` that hands over a part (it checks
    the worker without waiting, right after the hand-over; appends that only buffer a row do
    not check), ``flush``, or ``close``, which waits for every write and so never loses one.
    Which of them raises depends on how fast the worker fails; ``close`` still rewrites
    ``run.toml`` when it raises.
    """

    _MAX_BUFFERS = 3

    def __init__(
        self,
        run_dir: str | Path,
        columns: Sequence[tuple[str, str]],
        meta: Mapping[str, Any],
        *,
        part_rows: int = PART_ROWS,
        part_wall_s: float = PART_WALL_S,
        background: bool = False,
    ):
        import pyarrow as pa  # noqa: F401  (import cost paid before the loop)
        import pyarrow.parquet as pq  # noqa: F401

        names = [c[0] for c in columns]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise InputError(f"log columns: duplicate names {dup}")
        for name, kind in columns:
            if kind not in _KINDS:
                raise InputError(f"log column {name!r}: kind must be f8, i8 or bool, got {kind!r}")
        if part_rows < 1:
            raise InputError(f"part_rows: expected >= 1, got {part_rows}")
        # run_dir None: memory mode (a worker of a parallel batch): parts are kept as Arrow
        # tables in ``parts`` and nothing is written; :func:`write_run_folder` stores them
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.parts: list = []
        if self.run_dir is not None:
            self.samples_dir = self.run_dir / SAMPLES_DIR
            self.samples_dir.mkdir(parents=True, exist_ok=True)
        else:
            self.samples_dir = None
            background = False
        self.columns = tuple(names)
        self.kinds = tuple(kind for _, kind in columns)
        self.part_rows = int(part_rows)
        self.part_wall_s = float(part_wall_s)
        # rows are packed straight into the buffer's bytes (half the cost of buf[k] = row)
        self._pack = struct.Struct(f"={len(names)}d").pack_into
        self._row_bytes = 8 * len(names)
        self._buf, self._mem = self._new_buffer()
        self._k = 0
        self.n_samples = 0
        self.n_parts = 0
        self._t_part = time.monotonic()
        self._closed = False
        self.background = bool(background)
        self._free: list = []
        self._pending: list = []  # (future, buffer, memoryview), oldest first
        self._executor = None
        if self.background:
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="munin-log")
        self.meta = dict(meta)
        self.meta.setdefault("end_reason", RUNNING)
        self.meta["columns"] = list(self.columns)
        if self.run_dir is not None:
            write_run_toml(self.run_dir, self.meta)
        self._warm_up()

    def _new_buffer(self):
        buf = np.zeros((self.part_rows, len(self.columns)), dtype=np.float64)
        return buf, memoryview(buf).cast("B")

    def _warm_up(self) -> None:
        """Write one row of this schema to memory once: pyarrow imports pandas and more on the
        first Parquet write (~0.3 s), which must not happen inside the control loop."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(self._table(np.zeros((1, len(self.columns)))), pa.BufferOutputStream(), use_dictionary=False)

    def _table(self, buf):
        import pyarrow as pa

        arrays = []
        for j, kind in enumerate(self.kinds):
            col = buf[:, j]
            if kind == "f8":
                arrays.append(pa.array(col.copy()))
            elif kind == "i8":
                arrays.append(pa.array(col.astype(np.int64)))
            else:
                arrays.append(pa.array(col != 0.0))
        return pa.Table.from_arrays(arrays, names=list(self.columns))

    def _write_part(self, buf, k: int, index: int) -> None:
        import pyarrow.parquet as pq

        table = self._table(buf[:k])
        if self.run_dir is None:
            self.parts.append(table)
            return
        name = f"part-{index:06d}.parquet"
        tmp = self.samples_dir / f".{name}.tmp"
        # no dictionary encoding: float samples rarely repeat, and it triples the write time
        pq.write_table(table, tmp, use_dictionary=False)
        os.replace(tmp, self.samples_dir / name)

    def append(self, row) -> None:
        """Add one row (a tuple of numbers in column order; bools and ints are fine)."""
        k = self._k
        try:
            self._pack(self._mem, k * self._row_bytes, *row)
        except struct.error as exc:
            raise ValueError(f"log row: expected {len(self.columns)} numbers in column order ({exc})") from None
        k += 1
        self._k = k
        if k == self.part_rows or ((k & 63) == 0 and time.monotonic() - self._t_part >= self.part_wall_s):
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows as the next part (nothing if the buffer is empty); in
        background mode, hand them to the worker."""
        k = self._k
        self._t_part = time.monotonic()
        if k == 0:
            self._reap(wait_all=False)
            return
        index = self.n_parts
        self.n_parts += 1
        self.n_samples += k
        self._k = 0
        if self._executor is None:
            self._write_part(self._buf, k, index)
            return
        fut = self._executor.submit(self._write_part, self._buf, k, index)
        self._pending.append((fut, self._buf, self._mem))
        # take the loop's next buffer before checking the worker: a write error raised by the
        # check must not leave the loop filling the buffer it has just handed over
        if self._free:
            self._buf, self._mem = self._free.pop()
        elif len(self._pending) < self._MAX_BUFFERS:
            self._buf, self._mem = self._new_buffer()
        else:
            fut0, b0, m0 = self._pending[0]
            try:
                fut0.exception()  # wait for the oldest write (its error is raised just below)
            except BaseException:
                self._buf, self._mem = self._new_buffer()  # interrupted while waiting
                raise
            self._pending.pop(0)
            self._buf, self._mem = b0, m0
            fut0.result()
        self._reap(wait_all=False)

    def _reap(self, wait_all: bool) -> None:
        """Recycle the buffers of finished writes (all of them, waiting, if ``wait_all``);
        re-raise a worker's error."""
        while self._pending and (wait_all or self._pending[0][0].done()):
            fut, b, m = self._pending.pop(0)
            self._free.append((b, m))
            fut.result()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, end_reason: str, **end_fields: Any) -> None:
        """Write the last part (and wait for the worker) and rewrite ``run.toml`` with the end
        reason, ``end_utc``, ``n_samples``, ``n_parts`` and any ``end_fields``. A second call
        does nothing."""
        if self._closed:
            return
        try:
            try:
                self.flush()
            finally:
                if self._executor is not None:
                    try:
                        self._reap(wait_all=True)
                    finally:
                        self._executor.shutdown(wait=True)
        finally:
            self._closed = True
            self.meta.update(end_fields)
            self.meta["end_reason"] = end_reason
            self.meta["end_utc"] = utc_text(utc_now())
            self.meta["n_samples"] = self.n_samples
            self.meta["n_parts"] = self.n_parts
            if self.run_dir is not None:
                write_run_toml(self.run_dir, self.meta)


def protocol_file_meta(path: str | Path) -> dict:
    """``run.toml``'s ``[protocol_file]``: the file's path, sha256 and full contents."""
    pf = Path(path)
    return {"path": str(pf), "sha256": file_sha256(pf), "contents": pf.read_text(encoding="utf-8")}


def write_run_folder(runs_dir: str | Path, protocol: str, tag: str | None, meta: Mapping[str, Any], parts: Sequence,
                     *, protocol_file: str | Path | None = None) -> tuple[str, Path]:
    """Store a run made in memory (a worker's :class:`RunWriter` without a folder): a new run
    folder with its parts (each written under a hidden name, then renamed) and ``run.toml``
    (with the ``[protocol_file]`` of ``protocol_file``, read here). Returns ``(run_id, run_dir)``."""
    import pyarrow.parquet as pq

    run_id, run_dir = new_run_dir(runs_dir, protocol, tag)
    samples = run_dir / SAMPLES_DIR
    samples.mkdir(parents=True, exist_ok=True)
    full = dict(meta)
    full["run_id"] = run_id
    full["tag"] = run_id.split("-", 2)[2] if run_id.count("-") >= 2 else ""
    if protocol_file:
        full["protocol_file"] = protocol_file_meta(protocol_file)
    for i, table in enumerate(parts):
        name = f"part-{i:06d}.parquet"
        tmp = samples / f".{name}.tmp"
        pq.write_table(table, tmp, use_dictionary=False)
        os.replace(tmp, samples / name)
    write_run_toml(run_dir, full)
    return run_id, run_dir


# ----------------------------------------------------------------------------- readers
def _resolve_run_dir(run: str | Path, runs_dir: str | Path | None = None) -> Path:
    p = Path(run)
    if (p / RUN_FILE).exists():
        return p
    if runs_dir is not None:
        cand = Path(runs_dir) / str(run)
        if (cand / RUN_FILE).exists():
            return cand
        matches = sorted(d for d in Path(runs_dir).glob(f"{run}*") if (d / RUN_FILE).exists()) if Path(runs_dir).is_dir() else []
        if len(matches) == 1:
            return matches[0]
        if len(matches) > 1:
            raise InputError(f"RUN: {str(run)!r} matches {len(matches)} runs in {runs_dir}; give more of the id")
    where = f" (nor in {runs_dir})" if runs_dir is not None else ""
    raise InputError(f"RUN: no run folder with a {RUN_FILE} at {str(run)!r}{where}")


def read_meta(run_dir: str | Path) -> dict:
    path = Path(run_dir) / RUN_FILE
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: run file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None


def part_files(run_dir: str | Path) -> list[Path]:
    """The complete sample parts of a run, in order."""
    d = Path(run_dir) / SAMPLES_DIR
    if not d.is_dir():
        return []
    return sorted(f for f in d.glob("part-*.parquet"))


def read_run(run_dir: str | Path, *, runs_dir: str | Path | None = None, columns: Sequence[str] | None = None):
    """``(meta, samples)``: the parsed ``run.toml`` and a DataFrame of every complete part in
    order (an empty DataFrame with the logged column names if there is none yet)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    run_dir = _resolve_run_dir(run_dir, runs_dir)
    meta = read_meta(run_dir)
    files = part_files(run_dir)
    if not files:
        cols = list(columns) if columns is not None else list(meta.get("columns", []))
        return meta, pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    tables = [pq.read_table(f, columns=list(columns) if columns is not None else None) for f in files]
    df = pa.concat_tables(tables).to_pandas()
    return meta, df


def count_samples(run_dir: str | Path) -> int:
    """Rows in the complete parts (from the Parquet footers, without reading the data)."""
    import pyarrow.parquet as pq

    return sum(pq.read_metadata(f).num_rows for f in part_files(run_dir))


def list_runs(runs_dir: str | Path) -> list[dict]:
    """One dict per run folder under ``runs_dir`` (sorted by id): ``id``, ``path``,
    ``protocol``, ``start_utc``, ``n_samples``, ``end_reason`` (``"unfinished"`` for a run whose
    ``run.toml`` still says running: killed, or still going)."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        return []
    out = []
    for d in sorted(runs_dir.iterdir()):
        if not (d / RUN_FILE).is_file():
            continue
        try:
            meta = read_meta(d)
        except InputError:
            out.append({"id": d.name, "path": d, "protocol": "?", "start_utc": "", "n_samples": count_samples(d), "end_reason": "unreadable run.toml"})
            continue
        reason = str(meta.get("end_reason", RUNNING))
        n = meta.get("n_samples")
        if reason == RUNNING:
            reason = "unfinished"
            n = count_samples(d)
        out.append(
            {
                "id": str(meta.get("run_id", d.name)),
                "path": d,
                "protocol": str(meta.get("protocol", "?")),
                "start_utc": str(meta.get("start_utc", "")),
                "n_samples": int(n) if n is not None else count_samples(d),
                "end_reason": reason,
            }
        )
    return out


def summarize_samples(df, sample_time_s: float | None = None) -> dict:
    """Duration, pose ranges (measured and true when logged) and saturation share of a run."""
    out: dict[str, Any] = {"n_samples": int(len(df))}
    if len(df) == 0:
        return out
    t = df["t_s"].to_numpy() if "t_s" in df else None
    if t is not None:
        dt = float(sample_time_s) if sample_time_s else (float(np.median(np.diff(t))) if len(t) > 1 else 0.0)
        out["t_start_s"] = float(t[0])
        out["t_end_s"] = float(t[-1])
        out["duration_s"] = float(t[-1] - t[0] + dt)
    ranges = {}
    for col in ("p_theta_rad", "p_x_m", "p_y_m", "p_true_theta_rad", "p_true_x_m", "p_true_y_m"):
        if col in df:
            v = df[col].to_numpy(dtype=float)
            fin = v[np.isfinite(v)]
            ranges[col] = [float(fin.min()), float(fin.max())] if fin.size else None
    if ranges:
        out["ranges"] = ranges
    if "saturated" in df:
        out["saturated_share"] = float(np.mean(df["saturated"].to_numpy(dtype=bool)))
    for j in range(1, 5):
        c = f"i{j}_A"
        if c in df:
            out.setdefault("max_abs_current_A", []).append(float(np.max(np.abs(df[c].to_numpy(dtype=float)))))
    return out

