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
from typing import Any, Callable, Mapping, Sequence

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


def new_report_dir(reports_dir: str | Path, protocol: str, tag: str | None = None, *, name: str | None = None) -> tuple[str, Path]:
    """Create ``reports_dir/<UTC>-<protocol>-<tag>``, or ``reports_dir/<name>`` (the id of the
    validation or campaign it reports: one id for both), with a ``-2``... suffix on a clash.
    With ``name``, a folder of that name without its :data:`REPORT_FILE` (written last) is the
    same validation's or campaign's report whose build was interrupted: it is built again there
    (a resumed validation wrote ``<name>-2`` and left the unfinished ``<name>`` beside it)."""
    from munin_cli import logs

    rid = name or logs.make_run_id(protocol, tag, logs.utc_now())
    reports_dir = Path(reports_dir)
    reports_dir.mkdir(parents=True, exist_ok=True)
    base, n = rid, 1
    while True:
        d = reports_dir / rid
        try:
            d.mkdir()
            return rid, d
        except FileExistsError:
            if name and d.is_dir() and not (d / REPORT_FILE).exists():
                return rid, d
            n += 1
            rid = f"{base}-{n}"


def write_csv(df: pd.DataFrame, out_dir: Path, name: str) -> Path:
    from munin_cli.logs import write_atomic  # unique exclusive temporary file, fsync, rename

    path = Path(out_dir) / f"{name}.csv"
    write_atomic(path, df.to_csv(index=False, float_format="%.10g").encode("utf-8"), what="writing the report")
    return path


def read_csv(out_dir: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(Path(out_dir) / f"{name}.csv")


#: zlib level of the PNGs (matplotlib's default 6 took 0.35 s more on the step report's four
#: figures, for files 6 % smaller)
PNG_COMPRESS_LEVEL = 3


def _savefig_kwargs(fmt: str, dpi: int | None) -> dict:
    kw: dict = {"format": fmt}
    if fmt == "png":
        kw["pil_kwargs"] = {"compress_level": PNG_COMPRESS_LEVEL}
    if dpi is not None:
        kw["dpi"] = dpi
    return kw


def save_figure(fig, path: Path, dpi: int | None = 110, *, close: bool = True) -> Path:
    """The one way a figure is written: under a temporary name, fsynced and renamed (a kill
    leaves the old file or the new one, never half a PNG), PNGs at :data:`PNG_COMPRESS_LEVEL`;
    ``dpi`` None: matplotlib's ``savefig.dpi``; ``close``: close the figure afterwards."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from munin_cli.logs import write_file_atomic

    kw = _savefig_kwargs(path.suffix.lstrip(".").lower() or "png", dpi)
    write_file_atomic(path, lambda fh: fig.savefig(fh, **kw), what="writing the report")
    if close:
        plt = matplotlib_agg()
        plt.close(fig)
    return path


def warm_plots() -> None:
    """Import matplotlib with the report style (what a worker process pays before its first
    figure, about 0.5 s): submitted to a pool's workers while the runs are read and analysed."""
    matplotlib_agg()


def draw_png(draw: Callable, args: tuple, dpi: int | None = 110) -> bytes:
    """``draw(*args)`` (a function returning a Figure) drawn to PNG bytes, the way
    :func:`save_figure` writes them; the figure is closed. What a worker process runs to draw
    a report's figure (the caller writes the bytes with :func:`munin_cli.logs.write_atomic`)."""
    import io

    fig = draw(*args)
    try:
        buf = io.BytesIO()
        fig.savefig(buf, **_savefig_kwargs("png", dpi))
        return buf.getvalue()
    finally:
        matplotlib_agg().close(fig)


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


def _tick_labels(axis) -> tuple[list[str], list[float], str]:
    """The major tick labels ``axis`` will draw (those inside the view interval), their
    positions as fractions of the axis, and the offset text: what ``Axis._update_ticks``
    does, without making the Tick artists."""
    from matplotlib.ticker import NullFormatter

    fmt = axis.get_major_formatter()
    if isinstance(fmt, NullFormatter):
        return [], [], ""
    lo, hi = sorted(axis.get_view_interval())
    locs = np.asarray(axis.get_major_locator()(), dtype=float)
    labels = fmt.format_ticks(locs)
    span = (hi - lo) or 1.0
    tol = 1e-10 * span
    keep = [(s, (x - lo) / span) for x, s in zip(locs, labels) if lo - tol <= x <= hi + tol and s]
    return [s for s, _ in keep], [f for _, f in keep], fmt.get_offset() if hasattr(fmt, "get_offset") else ""


def fewer_ticks(axes, nbins: int = 6, x: bool = True, y: bool = True) -> None:
    """At most ``nbins`` + 1 major ticks on the x and/or y axis of each of ``axes``, at
    matplotlib's default steps (1, 2, 2.5, 5 x 10^n), instead of up to 10 on a large panel:
    enough to read a value, and each tick (label, mark, grid line) costs drawing time."""
    from matplotlib.ticker import MaxNLocator

    for ax in axes:
        for axis in (ax.xaxis,) * x + (ax.yaxis,) * y:
            axis.set_major_locator(MaxNLocator(nbins=nbins, steps=[1, 2, 2.5, 5, 10]))


def grid_layout(fig, pad: float = 1.08, suptitle_pad: float = 1.5) -> None:
    """Lay out a figure made by ``plt.subplots`` (one uniform grid) as ``tight_layout`` would,
    computed from the sizes of its texts instead of from the drawn artists' extents.

    ``tight_layout`` measures every artist of every axes (ticks, spines, lines, quivers) and
    then savefig draws it all again: on the step report's figures (66 panels) that took 2.3 s
    of 6.5 s, this takes 0.3 s. The margins come from what lies outside the axes in these
    figures: the tick labels (from the locators and formatters, incl. an offset text), the axis
    labels, the titles' heights (their widths do not count, as in tight_layout), a legend
    placed outside (``bbox_to_anchor`` x > 1), a figure legend above and the suptitle. Plotted
    artists are clipped to the axes and not looked at. ``pad`` (in font sizes) is the space
    at the figure edges and between neighbouring panels' labels, as ``tight_layout``'s pad
    and w_pad/h_pad; the suptitle keeps ``suptitle_pad`` font sizes below it."""
    import matplotlib as mpl
    from matplotlib import cbook

    try:  # matplotlib's own cache of text sizes (the draw finds the tick labels measured)
        from matplotlib.text import _get_text_metrics_with_cache as metrics
    except ImportError:  # pragma: no cover - older or newer matplotlib
        def metrics(renderer, text, fp, ismath, dpi):
            return renderer.get_text_width_height_descent(text, fp, ismath=ismath)

    axs = [ax for ax in fig.axes if ax.get_subplotspec() is not None and ax.get_visible()]
    if not axs:
        return
    rc = mpl.rcParams
    renderer = fig.canvas.get_renderer()
    px_pt = 72.0 / fig.dpi
    fsize = mpl.font_manager.FontProperties(size=rc["font.size"]).get_size_in_points()
    pad_pt = pad * fsize

    def size(text: str, fp) -> tuple[float, float]:
        """Width and height [pt] of a label as a Text lays it out: each line at least as high
        as "lp", lines 1.2 apart."""
        if not text:
            return 0.0, 0.0
        usetex = rc["text.usetex"]
        lp_h = metrics(renderer, "lp", fp, "TeX" if usetex else False, fig.dpi)[1]
        w, h = 0.0, 0.0
        for k, line in enumerate(text.split("\n")):
            lw, lh, _ = metrics(renderer, line, fp, "TeX" if usetex else cbook.is_math_text(line), fig.dpi)
            w = max(w, lw)
            h += max(lh, lp_h) if k == 0 else 1.2 * max(lh, lp_h)
        return w * px_pt, h * px_pt

    gs = axs[0].get_subplotspec().get_gridspec()
    nrows, ncols = gs.get_geometry()
    W, H = fig.get_size_inches() * 72.0
    yfp = mpl.font_manager.FontProperties(size=rc["ytick.labelsize"])
    xfp = mpl.font_manager.FontProperties(size=rc["xtick.labelsize"])
    tick_out = lambda ax_: rc[f"{ax_}tick.major.size"] * (rc[f"{ax_}tick.direction"] in ("out", "inout")) + rc[f"{ax_}tick.major.pad"]
    for _ in range(2):  # a second pass with the axes' new sizes (locators with nbins="auto", overhanging labels)
        left = [0.0] * ncols
        right = [0.0] * ncols
        top = [0.0] * nrows
        bottom = [0.0] * nrows
        for ax in axs:
            ss = ax.get_subplotspec()
            r0, r1, c0, c1 = ss.rowspan.start, ss.rowspan.stop - 1, ss.colspan.start, ss.colspan.stop - 1
            pos = ax.get_position()
            aw, ah = pos.width * W, pos.height * H
            ylabs, _yf, yoff = _tick_labels(ax.yaxis)
            xlabs, xf, xoff = _tick_labels(ax.xaxis)
            wy = max((size(s, yfp)[0] for s in ylabs), default=0.0)
            hx = max((size(s, xfp)[1] for s in xlabs), default=0.0)
            L = (tick_out("y") + wy if ylabs else 0.0)
            yl = ax.yaxis.label
            if yl.get_text() and yl.get_visible():
                L += rc["axes.labelpad"] + size(yl.get_text(), yl.get_fontproperties())[1]
            B = (tick_out("x") + hx if xlabs else 0.0)
            xl = ax.xaxis.label
            B_lab = B + (rc["axes.labelpad"] + size(xl.get_text(), xl.get_fontproperties())[1] if xl.get_text() and xl.get_visible() else 0.0)
            if xoff:
                B_lab = max(B_lab, B + ax.xaxis.OFFSETTEXTPAD + size(xoff, ax.xaxis.offsetText.get_fontproperties())[1])
            T = 0.0  # above the axes: the offset text of y (if any), then the title above it
            if yoff:
                T = ax.yaxis.OFFSETTEXTPAD + size(yoff, ax.yaxis.offsetText.get_fontproperties())[1]
            titles = [t for t in (ax.title, ax._left_title, ax._right_title) if t.get_text() and t.get_visible()]
            if titles:
                T += rc["axes.titlepad"] + max(size(t.get_text(), t.get_fontproperties())[1] for t in titles)
            # x tick labels are centred on their ticks: the outer ones may reach past the axes' sides
            # (the widths of the title and the x label do not count, as in tight_layout)
            R = 0.0
            for s, f in zip(xlabs, xf):
                half = size(s, xfp)[0] / 2
                R = max(R, half - (1.0 - f) * aw)
                L = max(L, half - f * aw)
            leg = ax.get_legend()
            if leg is not None and leg.get_visible():
                anchor = leg.get_bbox_to_anchor().transformed(ax.transAxes.inverted())
                if anchor.x0 > 1.0:
                    R = max(R, (anchor.x0 - 1.0) * aw + leg.get_window_extent(renderer).width * px_pt)
            left[c0] = max(left[c0], L)
            right[c1] = max(right[c1], R)
            top[r0] = max(top[r0], T)
            bottom[r1] = max(bottom[r1], B_lab)
        sup = getattr(fig, "_suptitle", None)
        top_edge = pad_pt
        if sup is not None and sup.get_text():
            sup_y = sup.get_position()[1]
            top_edge = (1.0 - sup_y) * H + size(sup.get_text(), sup.get_fontproperties())[1] + suptitle_pad * fsize
        for leg in fig.legends:  # a figure legend above the panels (loc "upper ...")
            if leg.get_visible() and getattr(leg, "_loc", None) in (1, 2, 9):
                top_edge = max(top_edge, leg.get_window_extent(renderer).height * px_pt + pad_pt)
        gap_w = max((right[c] + left[c + 1] for c in range(ncols - 1)), default=0.0) + pad_pt
        gap_h = max((bottom[r] + top[r + 1] for r in range(nrows - 1)), default=0.0) + pad_pt
        l_, r_ = (pad_pt + left[0]) / W, 1.0 - (pad_pt + right[-1]) / W
        b_, t_ = (pad_pt + bottom[-1]) / H, 1.0 - (top_edge + top[0]) / H
        aw = (W * (r_ - l_) - (ncols - 1) * gap_w) / ncols
        ah = (H * (t_ - b_) - (nrows - 1) * gap_h) / nrows
        if aw <= 0 or ah <= 0:  # labels larger than the figure: leave it as it is
            return
        fig.subplots_adjust(left=l_, right=r_, bottom=b_, top=t_, wspace=gap_w / aw, hspace=gap_h / ah)
    # The title stays where matplotlib would put it (titlepad above the axes) when nothing is
    # above the axes: no y offset text, x ticks and label at the bottom. Saying so spares
    # every draw the y axis' tick layout that the title placement repeats (Axes.draw).
    for ax in axs:
        if (hasattr(ax, "_autotitlepos") and not _tick_labels(ax.yaxis)[2] and ax.xaxis.get_label_position() == "bottom"
                and ax.xaxis.get_ticks_position() == "bottom"):
            ax._autotitlepos = False


def dedupe_legend(ax, **kw) -> None:
    h, lab = ax.get_legend_handles_labels()
    seen = {}
    for hh, ll in zip(h, lab):
        if ll and not ll.startswith("_") and ll not in seen:
            seen[ll] = hh
    if seen:
        ax.legend(list(seen.values()), list(seen.keys()), **kw)
