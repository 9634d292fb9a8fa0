"""Reports laid beside the thesis (issue 13): our columns in the thesis' own conventions next to
the thesis' numbers (tables 6-1 and 6-2), captions citing the thesis table, our signed values
kept in the CSV; the spectrum legible at the peaks; report text naming a growing oscillation
and saturation; figures readable at 100 % zoom; one unit per quantity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reports(tmp_path_factory, munin_device):
    """Short spring and mass validations on the simulator (friction identified first)."""
    from test_report import short_files
    from test_validate_mass import identified_friction

    from munin_cli.jobs.validation import run_validation

    d = tmp_path_factory.mktemp("thesis")
    identified_friction(d, munin_device)
    files = short_files(d)
    return {name: run_validation(name, munin_device, d, d / "reports", protocol_file=files[name], keep_figures=True, progress=False)
            for name in ("spring", "mass")}


def test_table_6_2_beside_the_thesis_in_its_convention(reports):
    from munin_cli.protocols.common import reference_csv

    r = reports["mass"]
    rep = Path(r["report"])
    t = pd.read_csv(rep / "table_6_2_vs_thesis.csv")
    ref = reference_csv("table_6_2_desired_mass.csv").set_index("md_kg")
    ours = pd.read_csv(rep / "table_6_2.csv")
    for a in ("x", "y"):
        # thesis: (expected - dominant) / expected, positive when the handle is slower
        expect = 100.0 * (t.expected_rad_s - t[f"ours_dominant_{a}_rad_s"]) / t.expected_rad_s
        np.testing.assert_allclose(t[f"ours_error_{a}_pct_thesis_def"], expect, rtol=1e-7)
        assert ((t[f"ours_error_{a}_pct_thesis_def"] > 0) == (t[f"ours_dominant_{a}_rad_s"] < t.expected_rad_s)).all()
        # our signed values kept, in the CSV: the opposite sign
        np.testing.assert_allclose(t[f"ours_error_{a}_pct_signed"], ours[f"error_{a}_pct"], rtol=1e-7)
        np.testing.assert_allclose(t[f"ours_error_{a}_pct_signed"], -t[f"ours_error_{a}_pct_thesis_def"], rtol=1e-7)
        # the thesis' numbers as published, beside ours
        np.testing.assert_allclose(t[f"thesis_error_{a}_pct"], ref.loc[t.md_kg, f"error_{a}_pct"].to_numpy())
        np.testing.assert_allclose(t[f"thesis_dominant_{a}_rad_s"], ref.loc[t.md_kg, f"dominant_{a}_rad_s"].to_numpy())
    md = (rep / "report.md").read_text()
    assert "*Table 6-2 (thesis ch 6-3," in md and "(expected - dominant) / expected" in md
    assert "| ours: p_x error [%] | thesis: p_x error [%] |" in md


def test_table_6_1_beside_the_thesis_in_its_convention(reports):
    from munin_cli.protocols.common import reference_csv

    r = reports["spring"]
    rep = Path(r["report"])
    t = pd.read_csv(rep / "table_6_1_vs_thesis.csv")
    ours = t.dropna(subset=["ours_real_force_mag_N"])
    assert len(ours) >= 2 and (ours.ours_real_force_mag_N > 0).all()
    # within a row, the error in N and in % have the same sign (the thesis': estimate - real of magnitudes)
    assert (np.sign(ours.ours_error_thesis_N) == np.sign(ours.ours_error_thesis_pct)).all()
    np.testing.assert_allclose(ours.ours_error_thesis_N, ours.ours_estimate_mag_N - ours.ours_real_force_mag_N, rtol=1e-7)
    np.testing.assert_allclose(ours.ours_error_thesis_pct, 100 * ours.ours_error_thesis_N / ours.ours_real_force_mag_N, rtol=1e-7)
    # rows numbered from 1 per direction, the thesis' rows beside ours
    ref = reference_csv("table_6_1_static_force.csv")
    for axis in ("p_x", "p_y"):
        sub = t[t.axis == axis]
        assert list(sub.row) == list(range(1, len(sub) + 1))
        np.testing.assert_allclose(sub.thesis_error_pct.dropna(), ref[ref.direction == axis].error_pct)
    # our signed values stay in static_force.csv
    sf = pd.read_csv(rep / "static_force.csv")
    assert (sf.real_force_N < 0).any() and {"error_N", "error_pct"} <= set(sf.columns)
    md = (rep / "report.md").read_text()
    assert "*Table 6-1 (thesis ch 6-2, \"Static force estimations\"), row by row beside ours." in md
    assert "| ours: error [N] | ours: error [%] |" in md


def test_the_spectrum_is_legible_at_the_peaks(reports):
    fig = reports["mass"]["figures"]["mass_responses"]
    fig.canvas.draw()
    spectra = [ax for ax in fig.axes if "spectrum" in ax.get_title()]
    assert len(spectra) == 2  # one per axis, not x and y overlaid
    for ax in spectra:
        leg = ax.get_legend()
        assert leg is not None
        lb, ab = leg.get_window_extent(), ax.get_window_extent()
        assert lb.x0 >= ab.x1 - 1, "the legend must not cover the peaks"
        assert min(t.get_fontsize() for t in leg.get_texts()) >= 9
        labels = [t.get_text() for t in ax.texts]
        assert any(lab.endswith("rad/s") for lab in labels), labels  # each peak labelled with its frequency
        assert "rad/s" in ax.get_xlabel()


def test_figures_are_readable_at_100_percent(reports):
    for r in reports.values():
        for name, fig in r["figures"].items():
            fig.canvas.draw()
            w, h = fig.get_size_inches()
            n_cols = max(1, max(ax.get_subplotspec().get_geometry()[1] for ax in fig.axes if ax.get_subplotspec()))
            assert w / n_cols >= 5.0, (name, w, n_cols)
            sizes = [t.get_fontsize() for ax in fig.axes for t in (ax.title, ax.xaxis.label, ax.yaxis.label) if t.get_text()]
            sizes += [t.get_fontsize() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
            assert min(sizes) >= 9, (name, min(sizes))


def test_the_step_grid_figure_is_readable(tmp_path, munin_device):
    from munin_cli.report.common import REPORT_STYLE

    assert REPORT_STYLE["font.size"] >= 11 and REPORT_STYLE["legend.fontsize"] >= 10
    import inspect

    from munin_cli.report import validation as rv

    src = inspect.getsource(rv.step_grid_figure)
    assert "figsize=(5.4 * 2 * len(cols), 4.4 * len(zetas))" in src  # 5.4 x 4.4 in per panel at 100 dpi


def _fake_result(tables):
    from munin_cli.protocols.common import ProtocolResult

    return ProtocolResult("mass", tables, next(iter(tables)))


class _Spec:
    def __init__(self, name, duration_s=8.0, labels=None):
        self.name = name
        self.duration_s = duration_s
        self.labels = labels or {}


def test_the_saturation_note_says_which_share_and_which_repeat():
    from munin_cli.report.validation import stability_lines

    sat = pd.DataFrame({"t_s": np.arange(10) * 1e-3, "saturation_gain": [1.0] * 6 + [0.8] * 4})
    runs = [({"run_id": f"r{k}", "end_reason": "completed"}, sat, _Spec("grid-k1-z0.2-x", 1.0, {"repeat": k})) for k in range(2)]
    st = pd.DataFrame({"settling_s": [0.1, 0.1]})
    text = "\n".join(stability_lines("step", runs, _fake_result({"steps": st})))
    assert "grid-k1-z0.2-x (repeat 1) 40.0 %" in text and "grid-k1-z0.2-x (repeat 2) 40.0 %" in text
    assert "share of the whole run's ticks (the table's saturated_pct: of the ticks after the step)" in text


def test_report_text_names_a_growing_oscillation_and_saturation():
    from munin_cli.report.validation import stability_lines

    dm = pd.DataFrame({"md_kg": [0.2, 1.0], "axis": ["x", "x"], "decay_1_s": [-0.034, 0.1], "predicted_decay_1_s": [0.0006, 0.1]})
    quiet = pd.DataFrame({"t_s": np.arange(10) * 1e-3, "saturation_gain": np.ones(10)})
    sat = pd.DataFrame({"t_s": np.arange(10) * 1e-3, "saturation_gain": [1.0] * 7 + [0.8] * 3})
    runs = [({"run_id": "a", "end_reason": "completed"}, quiet, _Spec("mass-x-md0.2")),
            ({"run_id": "b", "end_reason": "completed"}, sat, _Spec("mass-x-md1"))]
    text = "\n".join(stability_lines("mass", runs, _fake_result({"desired_mass": dm})))
    assert "Growing oscillation (unstable): Md 0.2 kg in x" in text and "decay -0.0340 1/s" in text
    assert "Md 1 kg" not in text.split("Saturation")[0]
    assert "**Saturation**" in text and "1 of 2 runs" in text and "mass-x-md1 30.0 %" in text
    calm = stability_lines("mass", runs[:1], _fake_result({"desired_mass": dm.iloc[1:]}))
    assert calm == ["- None: no growing oscillation, every response settled, no motor saturated."]


def test_one_unit_per_quantity_torques_in_mN_m():
    from munin_cli.report.common import DISPLAY_UNITS, markdown_table

    assert DISPLAY_UNITS["torque"] == "mN m" and DISPLAY_UNITS["frequency"] == "rad/s"
    md = markdown_table(pd.DataFrame({"joint": [1], "max_difference_Nm": [0.0021]}))
    assert "max_difference [mN m]" in md and "| 2.1 |" in md
    import inspect

    from munin_cli.report import admittance, campaign, observer_plots

    assert 'set_ylabel("friction torque [mN m]")' in inspect.getsource(campaign._friction_figure)
    assert 'UNITS_W = ("mN m", "N", "N")' in inspect.getsource(admittance)
    assert "[Hz]" not in inspect.getsource(observer_plots)


def test_table_6_2_of_an_x_only_mass_test_has_no_y_of_ours():
    """A mass protocol run on x only: the thesis' y columns are not reported as ours (the merge
    marked only the column names both tables had, so the thesis' dominant_y_rad_s stood as ours)."""
    from munin_cli.protocols.common import ProtocolResult, reference_csv
    from munin_cli.report.validation import _thesis_tables

    ref = reference_csv("table_6_2_desired_mass.csv")
    ours = pd.DataFrame({"md_kg": ref.md_kg, "expected_rad_s": ref.expected_rad_s, "dominant_x_rad_s": ref.expected_rad_s * 0.99,
                         "error_x_pct": -1.0})
    t = _thesis_tables("mass", ProtocolResult("mass", {"table_6_2": ours}, "table_6_2"))["table_6_2_vs_thesis"]
    assert not [c for c in t.columns if c.startswith("ours_") and "_y_" in c], list(t.columns)
    np.testing.assert_allclose(t.ours_dominant_x_rad_s, ours.dominant_x_rad_s)
    np.testing.assert_allclose(t.thesis_dominant_x_rad_s, ref.dominant_x_rad_s)
    np.testing.assert_allclose(t.thesis_expected_rad_s, ref.expected_rad_s)
