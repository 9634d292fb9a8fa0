"""Report of the bandwidth protocol (issue 14): Bode diagram of the measured H1 estimate of
W_ext_hat / W_ext_true beside the design's predicted G(jw), coherence, and the table."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping



def bode_figure(result, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    resp = result.tables["response"]
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for axis, sub in resp.groupby("axis", sort=False):
        l1, = a1.semilogx(sub.frequency_hz, sub.gain_db, "o", ms=3, label=f"{axis} measured (H1)")
        a1.semilogx(sub.frequency_hz, sub.predicted_gain_db, "-", color=l1.get_color(), label=f"{axis} predicted G(jw)")
        a2.semilogx(sub.frequency_hz, sub.phase_deg, "o", ms=3, color=l1.get_color())
        a2.semilogx(sub.frequency_hz, sub.predicted_phase_deg, "-", color=l1.get_color())
        a3.semilogx(sub.frequency_hz, sub.coherence, "o-", ms=3, color=l1.get_color(), label=axis)
    a1.axhline(-3, color="k", lw=0.5, ls=":")
    a1.set_ylabel("|W_ext_hat / W_ext| [dB]")
    a2.set_ylabel("phase [deg]")
    a3.set_ylabel("coherence")
    a3.set_ylim(0.0, 1.05)  # coherence is in [0, 1]; near 1 everywhere the default axis had a 1e-12 offset
    a3.ticklabel_format(axis="y", useOffset=False)
    a3.set_xlabel("frequency [Hz]")
    for a in (a1, a2, a3):
        a.grid(True, which="both", lw=0.3)
    a1.legend(fontsize=7)
    t = result.tables["bandwidth"]
    a1.set_title(f"force estimate vs true wrench: estimator {t.estimator.iloc[0]}, law {t.law.iloc[0]}" if len(t) else "")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    from munin_cli.report.common import save_figure

    save_figure(fig, path, dpi=120)
    return path


def write(result, out_dir: Path, info: Mapping) -> dict:
    from munin_cli.report.common import markdown_table

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, df in result.tables.items():
        p = out_dir / f"{name}.csv"
        df.to_csv(p, index=False)
        files[name] = str(p)
    fig = bode_figure(result, out_dir / "bode.png")
    t = result.tables["bandwidth"]
    cols = ["axis", "bandwidth_hz", "predicted_bandwidth_hz", "gain_err_1hz_db", "phase_err_1hz_deg", "gain_err_5hz_db",
            "phase_err_5hz_deg", "gain_err_10hz_db", "phase_err_10hz_deg", "max_gain_err_db", "max_phase_err_deg",
            "min_coherence_10hz", "rest_noise_rms"]
    lines = [
        "# Force-estimate bandwidth (issue 14)",
        "",
        f"Observer `{info.get('observer', '?')}` (estimator `{t.estimator.iloc[0] if len(t) else '?'}`, law "
        f"`{t.law.iloc[0] if len(t) else '?'}`), profile `{info.get('profile', '?')}`, seed {info.get('seed', '?')}, "
        f"friction table `{info.get('friction_table') or 'none'}`, protocol file `{info.get('protocol_file', '?')}`.",
        "",
        "Measured: H1 = sum Y X* / sum |X|^2 over whole multisine periods (X the simulator's true wrench, Y the estimate); "
        "predicted: the design's G(jw) from the discrete closed loop with the rendered admittance, times exp(j w Ts / 2) "
        "(the simulator applies the wrench at the middle of each period, the log samples it at the tick). Errors = measured "
        "- predicted; max over the lines up to 10 Hz with coherence >= the protocol's min_coherence. Rest noise: std of the "
        "estimate [N or N m] with the handle at rest before the multisine.",
        "",
        markdown_table(t, cols),
        "",
        "![Bode](bode.png)",
        "",
    ]
    (out_dir / "report.md").write_text("\n".join(lines), encoding="utf-8")
    return {"dir": str(out_dir), "files": files, "figures": [str(fig)]}
