"""Report folders: markdown, CSV tables, PNG figures (matplotlib, Agg) and ``report.toml``.

A report folder ``<reports-dir>/<report-id>/`` (``<report-id>`` = ``<UTC>-<protocol>-<tag>``)
holds ``report.md``, every table as ``<name>.csv``, every figure as ``<name>.png`` and a small
``report.toml`` naming the protocol and the runs it came from, so that ``munin report`` can
rebuild it from the logs alone.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.errors import InputError

REPORT_FILE = "report.toml"
MARKDOWN_FILE = "report.md"


#: one look for every report figure: text readable at 100 % zoom of the PNG (saved at
#: 100-110 dpi, so 11 pt is about 15 px)
REPORT_STYLE = {
    "font.size": 11,
    "axes.titlesize": 12,
    "axes.labelsize": 11,
    "xtick.labelsize": 10,
    "ytick.labelsize": 10,
    "legend.fontsize": 10,
    "figure.titlesize": 14,
    "lines.linewidth": 1.3,
}

#: one unit per quantity in every report's text and figures (CSV columns stay SI, the unit in
#: the name): torques in mN m (friction and the theta wrench are a few mN m), forces in N,
#: positions in m and rad, frequencies in rad/s (as the thesis' table 6-2), times in s
DISPLAY_UNITS = {"torque": "mN m", "force": "N", "frequency": "rad/s", "time": "s"}
TORQUE_SCALE = 1e3  # N m -> mN m


def use_report_style() -> None:
    """Apply :data:`REPORT_STYLE` (for figures made as ``matplotlib.figure.Figure`` directly)."""
    import matplotlib

    matplotlib.rcParams.update(REPORT_STYLE)


def matplotlib_agg():
    """``matplotlib.pyplot`` on the Agg backend (no display needed), with :data:`REPORT_STYLE`."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plt.rcParams.update(REPORT_STYLE)
    return plt


def new_report_dir(reports_dir: str | Path, protocol: str, tag: str | None = None) -> tuple[str, Path]:
    """Create ``reports_dir/<UTC>-<protocol>-<tag>`` (a ``-2``... suffix on a clash)."""
    from munin_cli import logs

    when = logs.utc_now()
    rid = logs.make_run_id(protocol, tag, when)
    reports_dir = Path(reports_dir)
    reports_dir.mkdir(parents=True, exist_ok=True)
    base, n = rid, 1
    while True:
        d = reports_dir / rid
        try:
            d.mkdir()
            return rid, d
        except FileExistsError:
            n += 1
            rid = f"{base}-{n}"


def write_csv(df: pd.DataFrame, out_dir: Path, name: str) -> Path:
    from munin_cli.logs import write_atomic  # unique exclusive temporary file, fsync, rename

    path = Path(out_dir) / f"{name}.csv"
    write_atomic(path, df.to_csv(index=False, float_format="%.10g").encode("utf-8"), what="writing the report")
    return path


def read_csv(out_dir: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(Path(out_dir) / f"{name}.csv")


def save_figure(fig, path: Path, dpi: int = 110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from munin_cli.logs import write_file_atomic

    write_file_atomic(path, lambda fh: fig.savefig(fh, dpi=dpi, format=path.suffix.lstrip(".") or "png"), what="writing the report")
    plt = matplotlib_agg()
    plt.close(fig)
    return path


def _fmt(v: Any, digits: int) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isnan(f):
            return "–"
        return f"{f:.{digits}g}"
    return str(v)


def markdown_table(df: pd.DataFrame, columns: Sequence[str] | None = None, digits: int = 4,
                   headers: Mapping[str, str] | None = None) -> str:
    """A GitHub markdown table of ``df`` (selected ``columns``; NaN shown as a dash).

    Torque columns (``*_Nm``, SI in the CSV) are shown in mN m with the unit in the header
    (:data:`DISPLAY_UNITS`), unless ``headers`` names them."""
    cols = list(columns) if columns is not None else list(df.columns)
    cols = [c for c in cols if c in df.columns]
    headers = dict(headers or {})
    torque = [c for c in cols if c.endswith("_Nm") and c not in headers and pd.api.types.is_numeric_dtype(df[c])]
    if torque:
        df = df.copy()
        for c in torque:
            df[c] = df[c] * TORQUE_SCALE
            headers[c] = f"{c[:-3]} [mN m]"
    head = "| " + " | ".join(headers.get(c, c) for c in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    lines = [head, sep]
    for _, row in df[cols].iterrows():
        lines.append("| " + " | ".join(_fmt(row[c], digits) for c in cols) + " |")
    return "\n".join(lines)


def write_text(path: Path, text: str) -> Path:
    from munin_cli.logs import write_atomic

    path = Path(path)
    write_atomic(path, text.encode("utf-8"), what="writing the report")
    return path


def write_report_toml(out_dir: Path, info: Mapping[str, Any]) -> Path:
    from munin_cli.logs import dumps_toml

    return write_text(Path(out_dir) / REPORT_FILE, dumps_toml(info))


def read_report_toml(out_dir: str | Path) -> dict:
    path = Path(out_dir) / REPORT_FILE
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: report file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None


def saturated_segments(ax, x: np.ndarray, y: np.ndarray, mask: np.ndarray, label: str | None = "motor saturated") -> bool:
    """Overlay red the parts of the curve (x, y) where ``mask`` is true (gid ``saturated``);
    returns whether anything was drawn."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return False
    # include the sample after each saturated stretch so single ticks show as segments
    m = mask | np.concatenate([[False], mask[:-1]])
    ax.plot(np.where(m, x, np.nan), np.where(m, y, np.nan), color="red", lw=1.6, label=label, gid="saturated")
    return True


def dedupe_legend(ax, **kw) -> None:
    h, lab = ax.get_legend_handles_labels()
    seen = {}
    for hh, ll in zip(h, lab):
        if ll and not ll.startswith("_") and ll not in seen:
            seen[ll] = hh
    if seen:
        ax.legend(list(seen.values()), list(seen.keys()), **kw)
