"""Run folders: provenance in ``run.toml`` and samples as Parquet parts written while a run goes.

Layout (docs/logs.md documents every key and column)::

    data/runs/<run-id>/              <run-id> = <UTC yyyymmddThhmmssZ>-<protocol>-<tag>
        run.toml                     provenance, written at the start and rewritten at the end
        samples/part-000000.parquet  the samples, one part per 1000 ticks
        samples/part-000001.parquet
        samples/_journal-000002.rows the rows of the part being filled (raw float64 rows)
        ...

Durability (docs/logs.md "Crash safety"): the rows of the part being filled are appended to
an append-only journal (``_journal-NNNNNN.rows``: a small header, then raw float64 rows) every
``journal_rows`` rows (50 ms of device time at the session's sample time), so a process killed
at any moment (SIGKILL) loses at most that many rows; the journal of a part is removed once the
part is on disk. Readers read the parts and, for a part that is missing, its journal. Parts and
``run.toml`` are written under a unique hidden name (``.`` prefix, created exclusively and
never through a symbolic link), fsynced (each part as it is written, on the writer's worker
thread) and renamed atomically (``os.replace``), so a final name holds only a complete file. The samples live in their own folder because pyarrow would try to read
``run.toml`` as Parquet; pyarrow ignores the ``.`` and ``_`` names.

Rows are buffered in one preallocated float64 array (no per-tick DataFrame or dict); integer
and boolean columns are cast when a part is written (exact: counts stay far below 2**53).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import secrets
import socket
import struct
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from munin_cli.errors import DiskError, InputError, warn

SAMPLES_DIR = "samples"
RUN_FILE = "run.toml"
PART_ROWS = 1000
PART_WALL_S = None  # parts by rows only; the journal bounds what a kill loses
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


_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


def _nofollow_opener(path, flags):
    return os.open(path, flags | _O_NOFOLLOW | _O_CLOEXEC, 0o644)


def temp_name(path: Path) -> Path:
    """A unique hidden name beside ``path`` (``.<name>.<pid>-<random>.tmp``)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")


def temp_files(run_dir: str | Path) -> list[Path]:
    """The hidden temporary files (``.*.tmp``; munin names them :func:`temp_name`:
    ``.<name>.<pid>-<random>.tmp``) in a run folder and its samples folder, in order: files
    being written, or left by a write that a kill cut short. Every reader ignores them (pyarrow
    and pandas too: the ``.`` prefix)."""
    out: list[Path] = []
    for d in (Path(run_dir), Path(run_dir) / SAMPLES_DIR):
        try:
            out += sorted(f for f in d.iterdir() if f.name.startswith(".") and f.name.endswith(".tmp") and f.is_file())
        except OSError:
            continue
    return out


def _temp_pid(name: str) -> int | None:
    """The writer's process id in a :func:`temp_name`, or None if ``name`` is not one."""
    stem = name[:-4] if name.endswith(".tmp") else ""
    tail = stem.rsplit(".", 1)[-1] if "." in stem[1:] else ""
    pid, _, token = tail.partition("-")
    return int(pid) if pid.isdigit() and pid.isascii() and token and all(c in "0123456789abcdef" for c in token) else None


def _process_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, OSError):
        return False  # someone else's process (or not checkable): it may be writing
    return False


def tidy_temp_files(run_dir: str | Path, meta: Mapping | None = None) -> tuple[list[str], list[Path]]:
    """Remove the temporary files of ``run_dir`` that no writer will finish: all of them when
    ``run.toml`` says the run ended (its writer waited for every write before), else those of a
    writer process that is gone (the writer's host and pid are in ``run.toml``'s ``[writer]``;
    on another host, or for a name without a pid, nothing is removed). Returns ``(messages, kept)``: one line per file removed
    or that could not be removed, naming it, and the files left (a writer may be writing them)."""
    run_dir = Path(run_dir)
    files = temp_files(run_dir)
    if not files:
        return [], []
    if meta is None:
        try:
            meta = read_meta(run_dir)
        except InputError:
            meta = {}
    finished = str(meta.get("end_reason", RUNNING)) != RUNNING
    wr = meta.get("writer") if isinstance(meta.get("writer"), Mapping) else {}
    here = wr.get("host") == socket.gethostname()
    msgs, kept = [], []
    for f in files:
        pid = _temp_pid(f.name)
        if finished:
            why = "the run has ended"
        elif here and pid is not None and _process_gone(pid):
            why = f"its writer, process {pid}, is gone"
        else:
            kept.append(f)
            continue
        try:
            f.unlink()
        except FileNotFoundError:
            continue
        except OSError as exc:
            msgs.append(f"{f}: temporary file left by a write cut short; cannot remove it ({exc.strerror or exc}); ignored")
            kept.append(f)
            continue
        journaled = any((run_dir / SAMPLES_DIR).glob(f"{JOURNAL_PREFIX}*")) if (run_dir / SAMPLES_DIR).is_dir() else False
        msgs.append(f"{f}: removed a temporary file left by a write cut short ({why})"
                    + ("; the samples it held are in the run's journal" if journaled else ""))
    return msgs, kept


def open_exclusive(path: Path):
    """Open a new file for writing: created exclusively (``O_EXCL``: an existing file or a
    symbolic link at ``path`` is an error, never followed)."""
    return open(path, "xb", opener=_nofollow_opener)


def fsync_dir(path: Path) -> None:
    """fsync a folder (makes a rename in it durable); quietly nothing where not supported."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | _O_CLOEXEC)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_file_atomic(path: Path, write: Callable[[Any], None], *, what: str = "writing", sync: bool = True) -> None:
    """``write(fh)`` into a new hidden temporary file beside ``path`` (unique name, created
    exclusively, never through a link), fsync it (``sync``), then rename it over ``path`` and
    fsync the folder. On any error the temporary file is removed and nothing is left under
    ``path``'s name that was not there before; an OS error becomes a :class:`DiskError`
    naming ``what`` and the path."""
    path = Path(path)
    tmp = temp_name(path)
    try:
        with open_exclusive(tmp) as fh:
            write(fh)
            fh.flush()
            if sync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, DiskError):
            raise DiskError(what, getattr(exc, "filename", None) or path, exc) from None
        raise
    if sync:
        fsync_dir(path.parent)


def write_atomic(path: Path, data: bytes, *, what: str = "writing") -> None:
    """Write ``data`` to ``path`` atomically and durably (:func:`write_file_atomic`)."""
    write_file_atomic(path, lambda fh: fh.write(data), what=what)


def write_run_toml(run_dir: Path, meta: Mapping[str, Any]) -> None:
    write_atomic(Path(run_dir) / RUN_FILE, dumps_toml(meta).encode("utf-8"), what="writing the run file")


def read_text_file(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of a small input file; a missing, unreadable, binary or non-UTF-8 file is
    an :class:`InputError` naming it (exit 2)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: {what}: expected a file, got a folder") from None
    except OSError as exc:
        raise InputError(f"{path}: {what}: cannot read ({exc.strerror or exc})") from None
    if b"\x00" in data:
        raise InputError(f"{path}: {what}: expected UTF-8 text, got a binary file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: {what}: not UTF-8 text (byte {exc.start})") from None


def read_toml_file(path: str | Path, what: str = "file") -> dict:
    """A TOML file as a dict; missing, unreadable, binary, non-UTF-8 or invalid TOML is an
    :class:`InputError` naming the file (exit 2)."""
    text = read_text_file(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None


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


_REVISION: list[str] = []


def git_revision() -> str:
    """``git rev-parse HEAD`` of the package's checkout, or "" (quietly) if there is none.
    Asked once per process (a subprocess per run cost 2.4 ms, 180 times in a campaign's step
    validation): the code this process runs is the one it imported, whatever the checkout
    moves to meanwhile."""
    if not _REVISION:
        _REVISION.append(_git_revision())
    return _REVISION[0]


def _git_revision() -> str:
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


MAX_NAME = 64  # longest protocol name or tag in a run id (file names stay far below NAME_MAX)


def make_run_id(protocol: str, tag: str | None, when: _dt.datetime) -> str:
    """``<UTC yyyymmddThhmmssZ>-<protocol>-<tag>``; a 4-hex tag from time and pid if none."""
    for what, text in (("protocol", protocol), ("tag", tag or "")):
        if text and not all(c.isalnum() and c.isascii() or c in "-_" for c in text):
            raise InputError(f"{what}: expected letters, digits, '-' or '_', got {text!r}")
        if len(text) > MAX_NAME:
            raise InputError(f"{what}: expected at most {MAX_NAME} characters, got {len(text)}")
    if not protocol:
        raise InputError("protocol: expected a non-empty name")
    if not tag:
        tag = hashlib.sha1(f"{time.time_ns()}-{os.getpid()}".encode()).hexdigest()[:4]
    return f"{when.strftime('%Y%m%dT%H%M%SZ')}-{protocol}-{tag}"


def check_writable_dir(path: str | Path, what: str = "output folder") -> Path:
    """Create ``path`` (and its parents) if needed and check that a file can be created in it,
    before a run starts: a path that is a file, lies under a file, or is read-only or full is a
    :class:`DiskError` (exit 1) naming it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DiskError(f"creating the {what}", path, OSError(20, "Not a directory (a file is in the way)"))
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DiskError(f"creating the {what}", getattr(exc, "filename", None) or path, exc) from None
    probe = temp_name(path / "probe")
    try:
        with open_exclusive(probe) as fh:
            fh.write(b"munin")
    except OSError as exc:
        raise DiskError(f"writing in the {what}", path, exc) from None
    finally:
        try:
            os.unlink(probe)
        except OSError:
            pass
    return path


def new_run_dir(runs_dir: str | Path, protocol: str, tag: str | None = None, when: _dt.datetime | None = None) -> tuple[str, Path]:
    """Create ``runs_dir/<run-id>/samples`` and return (run_id, run_dir); a clash with an
    existing folder gets a ``-2``, ``-3``... suffix. A folder that cannot be created is a
    :class:`DiskError` naming it."""
    when = when or utc_now()
    run_id = make_run_id(protocol, tag, when)
    runs_dir = check_writable_dir(runs_dir, "runs folder")
    base, n = run_id, 1
    while True:
        run_dir = runs_dir / run_id
        try:
            run_dir.mkdir()
            break
        except FileExistsError:
            n += 1
            run_id = f"{base}-{n}"
        except OSError as exc:
            raise DiskError("creating the run folder", run_dir, exc) from None
    try:
        (run_dir / SAMPLES_DIR).mkdir()
    except OSError as exc:
        raise DiskError("creating the run folder", run_dir / SAMPLES_DIR, exc) from None
    return run_id, run_dir


# ----------------------------------------------------------------------------- writer
_KINDS = {"f8": np.float64, "i8": np.int64, "bool": np.bool_}
JOURNAL_PREFIX = "_journal-"
JOURNAL_SUFFIX = ".rows"
JOURNAL_MAGIC = b"MUNINJL1"
JOURNAL_ROWS = 50  # rows between journal writes (50 ms of device time at 1 kHz)
JOURNAL_DEVICE_S = 0.05  # device time between journal writes that start_run asks for


def part_name(index: int) -> str:
    return f"part-{index:06d}.parquet"


def journal_name(index: int) -> str:
    return f"{JOURNAL_PREFIX}{index:06d}{JOURNAL_SUFFIX}"


def journal_header(columns: Sequence[str], kinds: Sequence[str], index: int) -> bytes:
    """The journal's header: magic, a little-endian uint32 length, then JSON (columns,
    kinds, part index, byte order), padded with spaces so that the rows start at a multiple
    of 8 bytes."""
    head = json.dumps({"columns": list(columns), "kinds": list(kinds), "index": int(index), "byteorder": sys.byteorder,
                       "dtype": "float64"}).encode()
    pad = (-(len(JOURNAL_MAGIC) + 4 + len(head))) % 8
    head += b" " * pad
    return JOURNAL_MAGIC + struct.pack("<I", len(head)) + head


_WARM: set = set()  # the (columns, kinds) of the schemas written once in this process (RunWriter._warm_up)


class RunWriter:
    """Buffers rows in a preallocated array, journals them, and writes Parquet parts.

    ``columns``: sequence of ``(name, kind)`` with kind ``"f8"``, ``"i8"`` or ``"bool"``.
    ``append(row)`` takes one tuple of numbers in column order (bools and ints as numbers).
    ``meta`` is written to ``run.toml`` at once (``end_reason = "running"``) and again with
    the end fields by :meth:`close`.

    Every ``journal_rows`` rows the rows buffered since the last journal write are appended to
    the part's journal (``samples/_journal-NNNNNN.rows``, raw float64 rows after a header):
    a SIGKILL loses at most ``journal_rows`` rows. Every ``part_rows`` rows (or ``part_wall_s``
    of wall time, checked at the journal writes, when given) the buffer becomes the next
    Parquet part and its journal is removed. ``n_samples`` counts the rows on disk.

    Parts are encoded, written, fsynced and renamed on a worker thread, every run on disk
    (double buffering: the loop fills the next buffer while the previous part is written; at
    most three buffers, after which ``append`` waits for the oldest write): a part is durable
    about one write after its hand-over, not only at close, and the tick never waits for an
    fsync. The journal writes are inline (one ``write()`` of the new rows), or with
    ``background=True`` on a second worker thread, so that no tick waits for the disk at all:
    for real-time loops. :meth:`wait_written` waits for the parts handed over.

    An error of a write (disk full, folder gone; a :class:`munin_cli.errors.DiskError`, an
    ``OSError``) is raised once, by the first of these calls after the write has failed: an
    ``append`` that hands over a part or a journal write (it checks the workers without waiting,
    right after the hand-over; appends that only buffer a row do not check), ``flush``, or
    ``close``, which waits for every write and so never loses one. Which of them raises depends
    on how fast the worker fails; ``close`` still rewrites ``run.toml`` when it raises. The
    journal of a part whose write failed stays on disk and is read in its place.
    """

    _MAX_BUFFERS = 3

    def __init__(
        self,
        run_dir: str | Path,
        columns: Sequence[tuple[str, str]],
        meta: Mapping[str, Any],
        *,
        part_rows: int = PART_ROWS,
        part_wall_s: float | None = PART_WALL_S,
        journal_rows: int = JOURNAL_ROWS,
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
        if isinstance(part_rows, bool) or not isinstance(part_rows, int) or part_rows < 1:
            raise InputError(f"part_rows: expected an integer >= 1, got {part_rows!r}")
        if isinstance(journal_rows, bool) or not isinstance(journal_rows, int) or journal_rows < 1:
            raise InputError(f"journal_rows: expected an integer >= 1, got {journal_rows!r}")
        # run_dir None: memory mode (a worker of a parallel batch): parts are kept as Arrow
        # tables in ``parts`` and nothing is written; :func:`write_run_folder` stores them
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.parts: list = []
        if self.run_dir is not None:
            self.samples_dir = self.run_dir / SAMPLES_DIR
            try:
                self.samples_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise DiskError("creating the run folder", self.samples_dir, exc) from None
        else:
            self.samples_dir = None
            background = False
        self.columns = tuple(names)
        self.kinds = tuple(kind for _, kind in columns)
        self.part_rows = int(part_rows)
        self.part_wall_s = float(part_wall_s) if part_wall_s is not None and math.isfinite(part_wall_s) else None
        # memory mode: no journal (the rows only exist in this process anyway)
        self.journal_rows = int(journal_rows) if self.run_dir is not None else self.part_rows
        # rows are packed straight into the buffer's bytes (half the cost of buf[k] = row)
        self._pack = struct.Struct(f"={len(names)}d").pack_into
        self._row_bytes = 8 * len(names)
        self._n_cols = len(names)
        from munin_cli import fast

        _k = fast.kernels()
        self._row_into = None if _k is None else _k.row_into  # append_parts' packer (compiled path)
        self._buf, self._mem = self._new_buffer()
        self._k = 0
        self._j0 = 0  # rows of the buffer already journaled
        self._jnext = min(self.part_rows, self.journal_rows)  # append checks only this
        self.n_samples = 0  # rows on disk (in parts; after a failed part: see close)
        self.n_appended = 0
        self.n_parts = 0
        self._t_part = time.monotonic()
        self._closed = False
        self._failed = False
        self._jfds: dict[int, int] = {}
        self.background = bool(background)
        self._free: list = []
        self._pending: list = []  # (future, buffer, memoryview), oldest first
        self._jpending: list = []  # journal write futures, oldest first
        self._executor = None
        self._jexecutor = None
        if self.run_dir is not None:
            from concurrent.futures import ThreadPoolExecutor

            # every run on disk: parts encoded, written, fsynced and renamed off the tick
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="munin-log")
            if self.background:  # real-time loops: the journal writes off the tick too
                self._jexecutor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="munin-journal")
        self.meta = dict(meta)
        self.meta.setdefault("end_reason", RUNNING)
        # who writes this folder: a temporary file of a process that is gone is a leftover
        self.meta.setdefault("writer", {"host": socket.gethostname(), "pid": os.getpid()})
        self.meta["columns"] = list(self.columns)
        self.meta["journal_rows"] = self.journal_rows if self.run_dir is not None else 0
        self._raised = False
        self.n_later_errors = 0
        if self.run_dir is not None:
            try:
                write_run_toml(self.run_dir, self.meta)
            except BaseException:
                self._discard_empty_folder()
                raise
        self._warm_up()

    def _discard_empty_folder(self) -> None:
        """A run folder whose run.toml could not be written at the start holds nothing: remove
        it (only if empty), so no run folder without a run.toml is left behind."""
        for ex in (self._executor, self._jexecutor):
            if ex is not None:
                ex.shutdown(wait=False)
        for d in (self.samples_dir, self.run_dir):
            try:
                d.rmdir()
            except OSError:
                break

    def _new_buffer(self):
        buf = np.zeros((self.part_rows, len(self.columns)), dtype=np.float64)
        return buf, memoryview(buf).cast("B")

    def _warm_up(self) -> None:
        """Write one row of this schema to memory, once per process and schema: pyarrow imports
        pandas and more on the first Parquet write (~0.3 s), which must not happen inside the
        control loop."""
        key = (self.columns, self.kinds)
        if key in _WARM:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(self._table(np.zeros((1, len(self.columns)))), pa.BufferOutputStream(), use_dictionary=False)
        _WARM.add(key)

    def _table(self, buf):
        return rows_table(buf, self.columns, self.kinds)

    # -- journal
    def _jwrite(self, index: int, mem, a: int, b: int) -> None:
        """Append bytes ``mem[a:b]`` (whole rows) to the journal of part ``index``."""
        fd = self._jfds.get(index)
        try:
            if fd is None:
                # begun under a temporary name and renamed once its header is in: a kill never
                # leaves a journal without one under the journal's name (it leaves a temporary
                # file, which every reader ignores and removes once this writer is gone)
                final = self.samples_dir / journal_name(index)
                tmp = temp_name(final)
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW | _O_CLOEXEC, 0o644)
                try:
                    _write_all(fd, journal_header(self.columns, self.kinds, index))
                    os.rename(tmp, final)
                except BaseException:
                    os.close(fd)
                    try:
                        os.unlink(tmp)
                    except OSError:
                        pass
                    raise
                self._jfds[index] = fd
            _write_all(fd, mem[a:b])
        except OSError as exc:
            self._failed = True
            raise DiskError("writing the run log journal", self.samples_dir / journal_name(index), exc) from None

    def _jclose(self, index: int) -> None:
        fd = self._jfds.pop(index, None)
        if fd is not None:
            os.close(fd)

    def _journal(self, k: int) -> None:
        """Journal rows ``_j0 .. k`` of the current buffer (part ``n_parts``)."""
        rb = self._row_bytes
        a, self._j0 = self._j0, k
        self._jnext = min(self.part_rows, k + self.journal_rows)
        if self._jexecutor is None:
            self._jwrite(self.n_parts, self._mem, a * rb, k * rb)
            return
        self._jpending.append(self._jexecutor.submit(self._jwrite, self.n_parts, self._mem, a * rb, k * rb))
        self._jreap(wait_all=False)

    def _jreap(self, wait_all: bool, collect: list | None = None) -> None:
        while self._jpending and (wait_all or self._jpending[0].done()):
            fut = self._jpending.pop(0)
            try:
                fut.result()
            except BaseException as exc:
                self._worker_error(exc, collect)

    def _worker_error(self, exc: BaseException, collect: list | None) -> None:
        """A background write failed: raise it, unless one was raised already (then it is only
        counted: the caller knows the log is failing); ``collect`` gathers instead (close)."""
        self._failed = True
        if collect is not None:
            collect.append(exc)
            return
        if self._raised:
            self.n_later_errors += 1
            return
        self._raised = True
        raise exc

    # -- parts
    def _write_part(self, buf, k: int, index: int, journal_closed=None) -> None:
        import pyarrow.parquet as pq

        table = self._table(buf[:k])
        if self.run_dir is None:
            self.parts.append(table)
            self.n_samples += k
            return
        if journal_closed is not None:
            journal_closed.exception()  # the journal's last rows are written and its file closed
        else:
            self._jclose(index)
        final = self.samples_dir / part_name(index)
        try:
            data = encode_part(table)
            # fsynced before its rename: a power cut leaves the part complete or not there
            write_file_atomic(final, lambda fh: fh.write(data), what="writing the run log")
        except BaseException:
            self._failed = True
            raise
        try:
            os.unlink(self.samples_dir / journal_name(index))
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise DiskError("removing the run log journal", self.samples_dir / journal_name(index), exc) from None
        self.n_samples += k

    def append(self, row) -> None:
        """Add one row (a tuple of numbers in column order; bools and ints are fine)."""
        k = self._k
        try:
            self._pack(self._mem, k * self._row_bytes, *row)
        except struct.error as exc:
            raise ValueError(f"log row: expected {len(self.columns)} numbers in column order ({exc})") from None
        k += 1
        self._k = k
        if k >= self._jnext:
            self._due(k)

    def append_parts(self, *parts) -> None:
        """:meth:`append` of the row made of ``parts`` (tuples, lists, float64 arrays, in
        column order: the session's row), packed straight into the buffer by the compiled
        ``row_into`` (the same bytes as ``append(row(*parts))``, without the row's tuple)."""
        ri = self._row_into
        k = self._k
        try:
            if ri is None:
                raise TypeError
            ri(self._mem, k * self._row_bytes, self._n_cols, *parts)
        except (ValueError, TypeError):  # no kernel, or not the columns' count of numbers: append (in its words)
            self.append(tuple(v for part in parts for v in (part.tolist() if hasattr(part, "tolist") else part)))
            return
        k += 1
        self._k = k
        if k >= self._jnext:
            self._due(k)

    def _due(self, k: int) -> None:
        if k >= self.part_rows or (self.part_wall_s is not None and time.monotonic() - self._t_part >= self.part_wall_s):
            self.flush()
        else:
            self._journal(k)

    def flush(self) -> None:
        """Write the buffered rows as the next part (nothing if the buffer is empty); in
        background mode, hand them to the worker."""
        k = self._k
        self._t_part = time.monotonic()
        if k == 0:
            self._reap(wait_all=False)
            self._jreap(wait_all=False)
            return
        index = self.n_parts
        self.n_parts += 1
        self.n_appended += k
        j0 = self._j0
        self._k = 0
        self._j0 = 0
        self._jnext = min(self.part_rows, self.journal_rows)
        rb = self._row_bytes
        if self._executor is None:  # memory mode: the part is kept as an Arrow table
            self._write_part(self._buf, k, index)
            return
        # the last rows go to the journal too, until the part is on disk (a kill between the
        # hand-over and the rename loses nothing)
        jerr = None
        if self._jexecutor is None:
            try:
                if j0 < k:
                    self._jwrite(index, self._mem, j0 * rb, k * rb)
            except DiskError as exc:  # the part is still handed over; the error raised below
                jerr = exc
            finally:
                self._jclose(index)
            closed = None
        else:
            if j0 < k:
                self._jpending.append(self._jexecutor.submit(self._jwrite, index, self._mem, j0 * rb, k * rb))
            closed = self._jexecutor.submit(self._jclose, index)
        fut = self._executor.submit(self._write_part, self._buf, k, index, closed)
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
            try:
                fut0.result()
            except BaseException as exc:
                self._worker_error(exc, None)
        if jerr is not None:
            self._worker_error(jerr, None)
        self._reap(wait_all=False)
        self._jreap(wait_all=False)

    def _reap(self, wait_all: bool, collect: list | None = None) -> None:
        """Recycle the buffers of finished writes (all of them, waiting, if ``wait_all``);
        re-raise a worker's error (:meth:`_worker_error`)."""
        while self._pending and (wait_all or self._pending[0][0].done()):
            fut, b, m = self._pending.pop(0)
            self._free.append((b, m))
            try:
                fut.result()
            except BaseException as exc:
                self._worker_error(exc, collect)

    @property
    def closed(self) -> bool:
        return self._closed

    def wait_written(self) -> None:
        """Wait until every part handed over so far is on disk (written, fsynced, renamed, its
        journal removed); raise a write error the way :meth:`flush` does. For tests and tools
        that look at the folder while the run goes: the loop never needs it."""
        self._reap(wait_all=True)
        self._jreap(wait_all=True)

    def close(self, end_reason: str, **end_fields: Any) -> None:
        """Write the last part (and wait for the workers), fsync the parts, and rewrite
        ``run.toml`` with the end reason, ``end_utc``, ``n_samples`` (the rows on disk: the
        parts', plus a failed part's journal rows), ``n_parts`` and any ``end_fields``. A
        second call does nothing. The first write error is raised (after ``run.toml``)."""
        if self._closed:
            return
        errors: list = []
        try:
            try:
                self.flush()
            finally:
                if self._executor is not None:
                    try:
                        self._reap(wait_all=True, collect=errors)
                        self._jreap(wait_all=True, collect=errors)
                    finally:
                        for ex in (self._executor, self._jexecutor):
                            if ex is not None:
                                ex.shutdown(wait=True)
                for index in list(self._jfds):
                    self._jclose(index)
            if errors and not self._raised:
                self._raised = True
                raise errors[0]
            if self.run_dir is not None:
                fsync_dir(self.samples_dir)  # the journals' removals (each part's rename was)
        finally:
            self._closed = True
            self.meta.update(end_fields)
            self.meta["end_reason"] = end_reason
            self.meta["end_utc"] = utc_text(utc_now())
            n = self.n_samples
            if self._failed and self.run_dir is not None:
                try:
                    n = count_samples(self.run_dir)
                except Exception:  # pragma: no cover - counting must not hide the write error
                    pass
            self.meta["n_samples"] = n
            self.meta["n_parts"] = self.n_parts
            if self.run_dir is not None:
                write_run_toml(self.run_dir, self.meta)


def encode_part(table):
    """A part's Parquet bytes (encoded in memory, natively: then written with one ``write``).
    No dictionary encoding: float samples rarely repeat, and it triples the encoding time."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    # no column statistics either: nothing reads them, and they cost 15 % of the encoding
    pq.write_table(table, sink, use_dictionary=False, write_statistics=False)
    return sink.getvalue()


def _write_all(fd: int, data) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def rows_table(buf, columns: Sequence[str], kinds: Sequence[str]):
    """An Arrow table of float64 rows ``buf`` (n, len(columns)), columns cast to their kinds."""
    import pyarrow as pa

    arrays = []
    for j, kind in enumerate(kinds):
        col = buf[:, j]
        if kind == "f8":
            arrays.append(pa.array(np.ascontiguousarray(col)))
        elif kind == "i8":
            arrays.append(pa.array(col.astype(np.int64)))
        else:
            arrays.append(pa.array(col != 0.0))
    return pa.Table.from_arrays(arrays, names=list(columns))


def protocol_file_meta(path: str | Path) -> dict:
    """``run.toml``'s ``[protocol_file]``: the file's path, sha256 and full contents."""
    pf = Path(path)
    return {"path": str(pf), "sha256": file_sha256(pf), "contents": read_text_file(pf, "protocol file")}


def write_run_folder(runs_dir: str | Path, protocol: str, tag: str | None, meta: Mapping[str, Any], parts: Sequence,
                     *, protocol_file: str | Path | None = None) -> tuple[str, Path]:
    """Store a run made in memory (a worker's :class:`RunWriter` without a folder): a new run
    folder with its parts (each written under a unique hidden name, fsynced, then renamed) and
    ``run.toml`` (with the ``[protocol_file]`` of ``protocol_file``, read here; its
    ``n_samples`` counts the rows written). Returns ``(run_id, run_dir)``."""
    import pyarrow.parquet as pq

    run_id, run_dir = new_run_dir(runs_dir, protocol, tag)
    samples = run_dir / SAMPLES_DIR
    full = dict(meta)
    full["run_id"] = run_id
    full["tag"] = run_id.split("-", 2)[2] if run_id.count("-") >= 2 else ""
    if protocol_file:
        full["protocol_file"] = protocol_file_meta(protocol_file)
    full["journal_rows"] = 0
    n = 0
    for i, table in enumerate(parts):
        data = encode_part(table)
        write_file_atomic(samples / part_name(i), lambda fh, d=data: fh.write(d), what="writing the run log")
        n += table.num_rows
    full["n_samples"] = n
    full["n_parts"] = len(parts)
    write_run_toml(run_dir, full)
    return run_id, run_dir


# ----------------------------------------------------------------------------- readers
def _resolve_run_dir(run: str | Path, runs_dir: str | Path | None = None) -> Path:
    """The run folder of ``run``: a folder with a ``run.toml``, or the id (or a unique prefix of
    an id) of a run under ``runs_dir``."""
    text = str(run)
    if not text or "\x00" in text:
        raise InputError(f"RUN: expected a run id or a run folder, got {text!r}")
    p = Path(text)
    if _probe_file(p / RUN_FILE):
        return p
    if runs_dir is not None and "/" not in text and text not in (".", ".."):
        rd = Path(runs_dir)
        cand = rd / text
        if _probe_file(cand / RUN_FILE):
            return cand
        try:
            matches = sorted(d for d in rd.iterdir() if d.name.startswith(text) and _probe_file(d / RUN_FILE)) if rd.is_dir() else []
        except OSError as exc:
            raise DiskError("reading the runs folder", rd, exc) from None
        if len(matches) == 1:
            return matches[0]
        if len(matches) > 1:
            raise InputError(f"RUN: {text!r} matches {len(matches)} runs in {runs_dir}; give more of the id")
    where = f" (nor in {runs_dir})" if runs_dir is not None else ""
    raise InputError(f"RUN: no run folder with a {RUN_FILE} at {text!r}{where}")


def _probe_file(p: Path) -> bool:
    """``p.is_file()``, False for a name the OS refuses (too long, ...)."""
    try:
        return p.is_file()
    except (OSError, ValueError):
        return False


def read_meta(run_dir: str | Path) -> dict:
    """The parsed ``run.toml`` of a run folder; a missing, binary, non-UTF-8 or invalid file is
    an :class:`InputError` naming it."""
    return read_toml_file(Path(run_dir) / RUN_FILE, "run file")


def part_files(run_dir: str | Path) -> list[Path]:
    """The sample parts of a run, in order."""
    d = Path(run_dir) / SAMPLES_DIR
    try:
        return sorted(f for f in d.glob("part-*.parquet") if _index_of(f.name) is not None)
    except OSError:
        return []


def journal_files(run_dir: str | Path) -> list[Path]:
    """The journals of a run (parts being filled when the run was killed, or whose write
    failed), in order."""
    d = Path(run_dir) / SAMPLES_DIR
    try:
        return sorted(f for f in d.glob(f"{JOURNAL_PREFIX}*{JOURNAL_SUFFIX}") if _index_of(f.name) is not None)
    except OSError:
        return []


def _index_of(name: str) -> int | None:
    for pre, suf in (("part-", ".parquet"), (JOURNAL_PREFIX, JOURNAL_SUFFIX)):
        if name.startswith(pre) and name.endswith(suf):
            mid = name[len(pre): len(name) - len(suf)]
            if mid.isdigit() and mid.isascii():
                return int(mid)
    return None


class DamagedFile(Exception):
    pass


class IncompleteJournal(DamagedFile):
    """A journal shorter than its own header: created by a writer killed before the header was
    written (between ``open`` and the first write); it holds no rows, and is not damage."""


def read_journal_header(path: str | Path) -> tuple[dict, int]:
    """``(header, offset of the first row)`` of a journal; :class:`DamagedFile` if it is not one."""
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 and JOURNAL_MAGIC.startswith(head[:8]):
            raise IncompleteJournal("the header was never completed")
        if len(head) < 12 or head[:8] != JOURNAL_MAGIC:
            raise DamagedFile("not a munin journal (bad magic)")
        (n,) = struct.unpack("<I", head[8:12])
        if n > 1 << 20:
            raise DamagedFile("header too long")
        raw = fh.read(n)
    if len(raw) < n:
        raise IncompleteJournal("the header was never completed")
    try:
        hdr = json.loads(raw.decode("utf-8"))
        cols, kinds = list(hdr["columns"]), list(hdr["kinds"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise DamagedFile("header is not valid") from None
    if len(cols) != len(kinds) or any(k not in _KINDS for k in kinds) or hdr.get("byteorder") not in ("little", "big"):
        raise DamagedFile("header is not valid")
    return hdr, 12 + n


def read_journal(path: str | Path, columns: Sequence[str] | None = None):
    """The rows of a journal as an Arrow table (a torn last row, from a kill in the middle of
    a write, is left out); :class:`DamagedFile` if it is not readable."""
    hdr, off = read_journal_header(path)
    cols, kinds = hdr["columns"], hdr["kinds"]
    dtype = np.dtype("<f8" if hdr["byteorder"] == "little" else ">f8")
    with open(path, "rb") as fh:
        fh.seek(off)
        raw = fh.read()
    rb = 8 * len(cols)
    n = len(raw) // rb if rb else 0
    arr = np.frombuffer(raw, dtype=dtype, count=n * len(cols)).reshape(n, len(cols)).astype(np.float64)
    table = rows_table(arr, cols, kinds)
    if columns is not None:
        missing = [c for c in columns if c not in cols]
        if missing:
            raise DamagedFile(f"no column(s) {', '.join(missing)}")
        table = table.select(list(columns))
    return table


def _journal_rows(path: Path) -> int:
    hdr, off = read_journal_header(path)
    return max(0, (path.stat().st_size - off) // (8 * len(hdr["columns"]))) if hdr["columns"] else 0


@dataclass
class RunData:
    """A run as read: ``meta`` (run.toml), ``samples`` (DataFrame), ``problems`` (one line per
    unreadable or missing file, naming it), ``journal_rows`` (rows recovered from journals),
    ``leftovers`` (temporary files of writes cut short: removed, or ignored; not damage)."""

    run_dir: Path
    meta: dict
    samples: Any
    problems: list = field(default_factory=list)
    journal_rows: int = 0
    leftovers: list = field(default_factory=list)  # temporary files removed or ignored (one line each)

    @property
    def damaged(self) -> bool:
        return bool(self.problems)

    @property
    def unfinished(self) -> bool:
        return str(self.meta.get("end_reason", RUNNING)) == RUNNING

    @property
    def state(self) -> str:
        """``damaged``, ``unfinished`` (killed or still going), or ``complete``."""
        return "damaged" if self.damaged else "unfinished" if self.unfinished else "complete"


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:200]


def _sample_sources(run_dir: Path, meta: Mapping, problems: list) -> list[tuple[int, str, Path]]:
    """``(index, "part"|"journal", path)`` in order: each part, and the journal of each index
    that has no part; missing files become problems."""
    sdir = run_dir / SAMPLES_DIR
    # journals first: a live run renames part i into place before it removes journal i
    journals = {_index_of(f.name): f for f in journal_files(run_dir)}
    parts = {_index_of(f.name): f for f in part_files(run_dir)}
    n_meta = meta.get("n_samples")
    finished = str(meta.get("end_reason", RUNNING)) != RUNNING
    if not sdir.is_dir():
        if (isinstance(n_meta, int) and n_meta > 0) or not finished:
            problems.append(f"{sdir}: samples folder missing" + (f" (run.toml says {n_meta} samples)" if isinstance(n_meta, int) else ""))
        return []
    out = []
    indices = sorted(set(parts) | set(journals))
    n_parts = meta.get("n_parts") if finished else None
    top = max(indices[-1] + 1 if indices else 0, n_parts if isinstance(n_parts, int) and n_parts >= 0 else 0)
    for i in range(top):
        if i in parts:
            out.append((i, "part", parts[i]))
        elif i in journals:
            out.append((i, "journal", journals[i]))
        else:
            problems.append(f"{sdir / part_name(i)}: sample part missing")
    return out


def load_run(run: str | Path, *, runs_dir: str | Path | None = None, columns: Sequence[str] | None = None,
             warn_problems: bool = True) -> RunData:
    """Read a run tolerantly: every readable part (and the journal of a part that is missing),
    skipping what cannot be read with one warning naming the file (``warn_problems``); the
    run is ``damaged`` if anything was skipped or is missing. A missing or unreadable
    ``run.toml`` is an :class:`InputError`."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    run_dir = _resolve_run_dir(run, runs_dir)
    meta = read_meta(run_dir)
    leftovers, _ = tidy_temp_files(run_dir, meta)
    problems: list[str] = []
    cols = list(columns) if columns is not None else None
    release_memory()  # what earlier reads freed, before this one allocates (a long run: hundreds of MB)
    # pass 1: the parts' row counts (footers) and the journals (small: at most one part each)
    plan: list = []  # (kind, path, rows, journal table or None)
    for index, kind, path in _sample_sources(run_dir, meta, problems):
        try:
            if kind == "part":
                md = pq.read_metadata(path)
                if cols is not None:
                    have = set(md.schema.names)
                    missing = [c for c in cols if c not in have]
                    if missing:
                        raise DamagedFile(f"no column(s) {', '.join(missing)}")
                plan.append((kind, path, md.num_rows, None))
            else:
                t = read_journal(path, cols)
                plan.append((kind, path, t.num_rows, t))
        except IncompleteJournal:  # a kill between creating the journal and writing its header: no rows
            leftovers.append(f"{path}: journal begun when the writer was killed, before its header (no rows); ignored")
        except Exception as exc:  # a torn or foreign file: skip it, say which
            what = "sample part" if kind == "part" else "journal"
            problems.append(f"{path}: unreadable {what} skipped ({_short(exc)})")
    # pass 2: one array per column, filled part by part (peak memory: the samples and one part)
    arrays: dict = {}
    names: list = []
    n = 0
    jrows = 0
    total = sum(rows for _, _, rows, _ in plan)
    for kind, path, rows, jt in plan:
        try:
            t = jt if jt is not None else pq.read_table(path, columns=cols)
        except Exception as exc:
            problems.append(f"{path}: unreadable sample part skipped ({_short(exc)})")
            continue
        if not names:
            names = list(t.schema.names)
            for name, field_ in zip(names, t.schema):
                arrays[name] = np.empty(total, dtype=_numpy_dtype(field_.type))
        if list(t.schema.names) != names:
            problems.append(f"{path}: columns differ from the run's first part; skipped")
            continue
        m = min(t.num_rows, total - n)
        try:
            for name in names:
                arrays[name][n: n + m] = t.column(name).to_numpy()[:m]
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError) as exc:
            problems.append(f"{path}: columns of other types than the run's first part ({_short(exc)}); skipped")
            continue
        n += m
        if kind == "journal":
            jrows += m
        del t
    df = pd.DataFrame({k: (v if n == total else v[:n]) for k, v in arrays.items()}, copy=False) if names else None
    release_memory()  # the parts' decoding buffers
    if df is None:
        names = cols if cols is not None else [str(c) for c in meta.get("columns", [])] if isinstance(meta.get("columns"), list) else []
        df = pd.DataFrame({c: pd.Series(dtype=float) for c in names})
    n_meta = meta.get("n_samples")
    if str(meta.get("end_reason", RUNNING)) != RUNNING and isinstance(n_meta, int) and not isinstance(n_meta, bool) and len(df) < n_meta:
        problems.append(f"{run_dir / RUN_FILE}: n_samples = {n_meta} but {len(df)} samples are readable")
    if warn_problems:
        for p in leftovers + problems:
            warn(p)
    return RunData(run_dir, meta, df, problems, jrows, leftovers)


def release_memory() -> None:
    """Give freed memory back to the OS: Arrow's allocator and the C heap keep what a read
    of a long run freed (hundreds of MB), which a report that reads the run again would
    otherwise add on top. Quietly nothing where not supported."""
    try:
        import pyarrow as pa

        pa.default_memory_pool().release_unused()
    except Exception:  # pragma: no cover - older pyarrow
        pass
    global _LIBC
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC: Any = None


def _numpy_dtype(t) -> Any:
    import pyarrow as pa

    if pa.types.is_boolean(t):
        return np.bool_
    if pa.types.is_integer(t):
        return np.int64
    return np.float64


def read_run(run_dir: str | Path, *, runs_dir: str | Path | None = None, columns: Sequence[str] | None = None):
    """``(meta, samples)``: the parsed ``run.toml`` and a DataFrame of every readable part in
    order, plus the journal of a part a kill left unwritten (an empty DataFrame with the logged
    column names if there is none yet). Unreadable files are skipped with a warning
    (:func:`load_run`)."""
    r = load_run(run_dir, runs_dir=runs_dir, columns=columns)
    return r.meta, r.samples


def count_samples(run_dir: str | Path) -> int:
    """Rows on disk: the parts' (from their Parquet footers, without reading the data) and the
    journals' of parts that are missing; unreadable files count 0."""
    import pyarrow.parquet as pq

    n = 0
    run_dir = Path(run_dir)
    for _, kind, path in _sample_sources(run_dir, {}, []):
        try:
            n += pq.read_metadata(path).num_rows if kind == "part" else _journal_rows(path)
        except Exception:
            pass
    return n


def _quick_problems(d: Path, meta: Mapping) -> list[str]:
    """Cheap checks of a finished run (no data read): the parts run.toml counts are there and
    none is empty."""
    out = []
    sdir = d / SAMPLES_DIR
    n_meta, n_parts = meta.get("n_samples"), meta.get("n_parts")
    if not sdir.is_dir():
        if isinstance(n_meta, int) and n_meta > 0:
            out.append(f"{sdir}: samples folder missing (run.toml says {n_meta} samples)")
        return out
    parts = part_files(d)
    idx = {_index_of(f.name) for f in parts} | {_index_of(f.name) for f in journal_files(d)}
    if isinstance(n_parts, int) and not isinstance(n_parts, bool):
        for i in range(n_parts):
            if i not in idx:
                out.append(f"{sdir / part_name(i)}: sample part missing")
    for f in parts:
        p = _parquet_magic_problem(f)
        if p:
            out.append(p)
    return out


def _parquet_magic_problem(f: Path) -> str:
    """"" if ``f`` starts and ends with Parquet's magic (a cheap check: no data read)."""
    try:
        with open(f, "rb") as fh:
            head = fh.read(4)
            if len(head) < 4:
                return f"{f}: empty sample part"
            fh.seek(-4, os.SEEK_END)
            tail = fh.read(4)
    except OSError as exc:
        return f"{f}: unreadable sample part ({exc.strerror or exc})"
    if head != b"PAR1" or tail != b"PAR1":
        return f"{f}: not a Parquet file (damaged sample part)"
    return ""


def list_runs(runs_dir: str | Path, *, warn_problems: bool = False) -> list[dict]:
    """One dict per run folder under ``runs_dir`` (sorted by id): ``id``, ``path``,
    ``protocol``, ``start_utc``, ``n_samples``, ``end_reason`` (``"unfinished"`` for a run whose
    ``run.toml`` still says running: killed, or still going), ``state`` (``complete``,
    ``unfinished``, ``damaged``), ``problems`` (cheap checks: run.toml readable, the parts it
    counts present and not empty; unfinished runs' parts are counted from their footers) and
    ``temp_files`` (temporary files a live writer may still be writing; those of a writer that
    is gone are removed first, :func:`tidy_temp_files`, warned about with ``warn_problems``)."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        return []
    out = []
    try:
        entries = sorted(runs_dir.iterdir())
    except OSError as exc:
        raise DiskError("reading the runs folder", runs_dir, exc) from None
    for d in entries:
        try:
            if not (d / RUN_FILE).is_file():
                continue
        except OSError:
            continue
        try:
            meta = read_meta(d)
        except InputError as exc:
            probs = [str(exc)]
            out.append({"id": d.name, "path": d, "protocol": "?", "start_utc": "", "n_samples": count_samples(d),
                        "end_reason": "unreadable run.toml", "state": "damaged", "problems": probs,
                        "temp_files": [str(f) for f in temp_files(d)]})
            if warn_problems:
                warn(probs[0])
            continue
        reason = str(meta.get("end_reason", RUNNING))
        n = meta.get("n_samples")
        tidied, kept = tidy_temp_files(d, meta)
        if warn_problems:
            for m in tidied:
                warn(m)
        probs = []
        if reason == RUNNING:
            reason = "unfinished"
            n = count_samples(d)
            probs = [p for p in map(_parquet_magic_problem, part_files(d)) if p]
        else:
            probs = _quick_problems(d, meta)
        if warn_problems:
            for p in probs:
                warn(p)
        if not isinstance(n, int) or isinstance(n, bool):
            n = count_samples(d)
        out.append(
            {
                "id": str(meta.get("run_id", d.name)),
                "path": d,
                "protocol": str(meta.get("protocol", "?")),
                "start_utc": str(meta.get("start_utc", "")),
                "n_samples": int(n),
                "end_reason": reason,
                "state": "damaged" if probs else "unfinished" if reason == "unfinished" else "complete",
                "problems": probs,
                "temp_files": [str(f) for f in kept],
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

