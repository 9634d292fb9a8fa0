"""``munin place-observer``: observer gains by pole placement, filter B, predicted rendered dynamics."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from munin_cli.control.designs import DEFAULT_ESTIMATOR, DEFAULT_LAW
from munin_cli.jobs.observer import place_observer

from munin_cli.commands.common import given_options, DeviceFileOption, JsonOption, ctx_obj, print_json, resolve_device, with_options


def _print_human(r: dict) -> None:
    l1, l2 = r["L_pdot"], r["L_pddot"]
    print(f"observer {r['name']}  ->  {r['file']}{'  (active)' if r['active'] else ''}")
    est = r["estimator"]
    if est in ("thesis", "momentum"):  # (the Kalman filter has no poles of its own to place: its gain is the DARE's)
        print(
            "poles: theta {:g} Hz, x {:g} Hz, y {:g} Hz; zeta {:g}, {:g}, {:g}; Ts = {:g} s".format(
                *r["natural_frequency_hz"], *r["damping_ratio"], r["sample_time_s"]
            )
        )
    if est == "thesis":  # L and filter B are the thesis observer's; the other estimators do not use them
        print("L = [L_pdot; L_pddot]  (eq 5-1 layout; the thesis prints the two blocks in the other order)")
        for i in range(3):
            row = [0.0, 0.0, 0.0]
            row[i] = l1[i]
            print("  " + "  ".join(f"{v:12.4f}" for v in row) + ("   L_pdot [1/s]" if i == 0 else ""))
        for i in range(3):
            row = [0.0, 0.0, 0.0]
            row[i] = l2[i]
            print("  " + "  ".join(f"{v:12.4f}" for v in row) + ("   L_pddot [1/s^2]" if i == 0 else ""))
        b, a = r["filter_b"], r["filter_a"]
        if r["filter_mode"] == "none":
            print("no filter B (filter mode none): the force estimate is unfiltered")
        else:
            print(
                f"filter B ({r['filter_hz']:g} Hz, zeta {r['filter_zeta']:g}, ZOH): "
                f"({b[1]:.6g} z + {b[2]:.6g}) / (z^2 {a[1]:+.6g} z {a[2]:+.6g})   applied to the {r['filter_mode']} term"
            )
    else:
        ep = r["estimator_params"]
        keys = {"momentum": (("momentum_K1", "K1 [1/s]"), ("momentum_K2", "K2 [1/s]")),
                "kalman": (("kalman_q_w", "q_w [N m/sqrt(s), N/sqrt(s)]"), ("kalman_k_p", "gain k_p"), ("kalman_k_v", "gain k_v [1/s]"),
                           ("kalman_k_w", "gain k_w [N m/rad, N/m]"))}.get(est, ())
        for k, label in keys:
            if k in ep:
                print(f"{label}: " + ", ".join(f"{e:.6g}" for e in ep[k]) + "  (theta, x, y)")
        if "kalman_current_noise_A" in ep:
            print(f"current noise: {ep['kalman_current_noise_A']:g} A per motor per period")
    print(f"estimator {r['estimator']}, law {r['law']}" + "".join(
        f"; {k} = {', '.join(f'{e:.6g}' for e in v) if isinstance(v, list) else f'{v:.6g}'}" for k, v in r["law_params"].items()))
    pr = r["predicted"]
    print(
        "predicted spring-mass test (118 N/m, KPd = KDd = 0, model at p = 0, "
        f"m_x = {pr['m_model'][1]:.4f} kg, m_y = {pr['m_model'][2]:.4f} kg):"
    )
    print(f"  {'filter on':10s} {'axis':4s} {'Md kg':>6s} {'sqrt(k/Md)':>10s} {'freq rad/s':>10s} {'err %':>7s} {'zeta':>7s} {'decay 1/s':>9s}"
          f" {'added N s/m':>11s}")
    rows = pr.get("mass_test") or pr["design_mass_test"]
    for row in rows:
        f = f"{row['frequency_rad_s']:10.3f}" if row["oscillates"] else f"{'none':>10s}"
        # no oscillation (real poles: the handle creeps): no frequency, so no frequency error (not -100 %)
        err = f"{row['frequency_error_pct']:7.2f}" if row["oscillates"] else f"{'-':>7s}"
        added = 2.0 * row["md_kg"] * row["decay_rate_1_s"]
        mode = row["filter_mode"] if est == "thesis" else "-"
        print(
            f"  {mode:10s} {row['axis']:4s} {row['md_kg']:6g} {row['expected_rad_s']:10.3f} {f} "
            f"{err} {row['damping_ratio']:7.4f} {row['decay_rate_1_s']:9.4f} {added:11.4f}"
            + ("" if row["decay_rate_1_s"] > 0 else "  GROWS")
        )
    print("predicted force-estimate response G(jw) (model-perfect):")
    for axis, g in pr["estimate_response"].items():
        pts = ", ".join(f"{f:g} Hz {db:+.2f} dB {ph:+.1f} deg" for f, db, ph in zip(g["at_hz"], g["gain_db"], g["phase_deg"]))
        print(f"  {axis:5s} -3 dB at {g['bandwidth_hz']:.1f} Hz; {pts}")
    for p in r.get("plots", []):
        print(f"plot: {p}")


def _check_design_options(sample_time_s: float, **values) -> None:
    """The pole-placement options, checked where the user typed them (the design functions
    below the CLI speak of "observer natural frequency", not of --xy-hz)."""
    import math

    from munin_cli.control.observer import FILTER_MODES
    from munin_cli.errors import InputError

    from munin_cli.control.filters import MIN_FREQUENCY_HZ

    nyquist = 0.5 / float(sample_time_s)
    for key, opt in (("theta_hz", "--theta-hz"), ("xy_hz", "--xy-hz"), ("filter_hz", "--filter-hz")):
        v = values[key]
        if not (math.isfinite(v) and MIN_FREQUENCY_HZ <= v < nyquist):
            raise InputError(f"{opt}: expected a frequency between {MIN_FREQUENCY_HZ:g} Hz and the Nyquist frequency {nyquist:g} Hz "
                             f"(sample time {sample_time_s:g} s), got {v:g}")
    from munin_cli.limits import PROTOCOL  # the damping ratios' physical range (docs/limits.md)

    for key, opt in (("zeta", "--zeta"), ("filter_zeta", "--filter-zeta")):
        v = values[key]
        if not (math.isfinite(v) and v > 0 and PROTOCOL["filter_zeta"].ok(v)):
            raise InputError(f"{opt}: expected a damping ratio in (0, {PROTOCOL['filter_zeta'].hi:g}], got {v:g}")
    if values["filter_mode"] not in FILTER_MODES:
        raise InputError(f"--filter-mode: expected one of {', '.join(FILTER_MODES)}, got {values['filter_mode']!r}")


#: which design uses which option (the others' values would be stored and ignored): the thesis
#: observer uses the poles and filter B, the momentum observer the poles only, the Kalman filter
#: neither (its own q_w and current noise); only the virtual law has an inner loop and a lead
_USED_BY = {
    "theta_hz": ("--theta-hz", "estimator", ("thesis", "momentum")), "xy_hz": ("--xy-hz", "estimator", ("thesis", "momentum")),
    "zeta": ("--zeta", "estimator", ("thesis", "momentum")),
    "filter_hz": ("--filter-hz", "estimator", ("thesis",)), "filter_zeta": ("--filter-zeta", "estimator", ("thesis",)),
    "filter_mode": ("--filter-mode", "estimator", ("thesis",)),
    "kalman_q_w": ("--kalman-q-w", "estimator", ("kalman",)), "current_noise": ("--current-noise", "estimator", ("kalman",)),
    "inner_hz": ("--inner-hz", "law", ("virtual",)), "inner_zeta": ("--inner-zeta", "law", ("virtual",)),
    "lead": ("--lead", "law", ("virtual",)), "lead_hz": ("--lead-hz", "law", ("virtual",)),
}


def _check_options_used(ctx: typer.Context, estimator: str, law: str) -> None:
    """An option typed for a design that does not use it is refused (it was silently ignored)."""
    from munin_cli.errors import InputError

    chosen = {"estimator": estimator, "law": law}
    given = set(given_options(ctx, {param: opt for param, (opt, _, _) in _USED_BY.items()}))
    for param, (opt, what, users) in _USED_BY.items():
        if chosen[what] not in users and opt in given:
            raise InputError(f"{opt}: not used by --{what} {chosen[what]} (only by --{what} {' or '.join(users)}); "
                             f"leave it out or choose that --{what}")


def register(app: typer.Typer) -> None:
    @app.command("place-observer")
    @with_options(name="--name", estimator="--estimator", law="--law", kalman_q_w="--kalman-q-w", current_noise_A="--current-noise",
                  inner_hz="--inner-hz", inner_zeta="--inner-zeta", lead_s="--lead", lead_hz="--lead-hz")
    def place_observer_cmd(
        ctx: typer.Context,
        theta_hz: Annotated[float, typer.Option("--theta-hz", help="Observer natural frequency for theta [Hz].")] = 10.0,
        xy_hz: Annotated[float, typer.Option("--xy-hz", help="Observer natural frequency for x and y [Hz].")] = 20.0,
        zeta: Annotated[float, typer.Option("--zeta", help="Observer damping ratio.")] = 0.5,
        filter_hz: Annotated[float, typer.Option("--filter-hz", help="Force-estimate filter B natural frequency [Hz].")] = 10.0,
        filter_zeta: Annotated[float, typer.Option("--filter-zeta", help="Filter B damping ratio.")] = 0.8,
        filter_mode: Annotated[
            str, typer.Option("--filter-mode", help="What filter B filters: 'derivative' (the thesis' text), the 'whole' estimate, or 'none' (no filter B: the estimate unfiltered).")
        ] = "derivative",
        estimator: Annotated[str, typer.Option("--estimator", help="Force estimator: thesis (eq 5-2), momentum (generalized momentum) or kalman (docs/control.md).")] = DEFAULT_ESTIMATOR,
        law: Annotated[str, typer.Option("--law", help="Admittance law: thesis (eq 5-4) or virtual (virtual model with an inner loop).")] = DEFAULT_LAW,
        kalman_q_w: Annotated[Optional[float], typer.Option("--kalman-q-w", help="Kalman: random-walk intensity of the force in x, y [N/sqrt(s)] (theta scaled by 0.0025 m; default 5).")] = None,
        current_noise: Annotated[Optional[float], typer.Option("--current-noise", help="Kalman: amplifier current noise per motor per period [A].")] = None,
        inner_hz: Annotated[Optional[float], typer.Option("--inner-hz", help="Virtual law: inner-loop natural frequency in x, y [Hz] (theta half of it).")] = None,
        inner_zeta: Annotated[Optional[float], typer.Option("--inner-zeta", help="Virtual law: inner-loop damping ratio.")] = None,
        lead: Annotated[Optional[float], typer.Option("--lead", help="Virtual law: lead on the estimate [s] (default: the estimate's delay + 1 sample).")] = None,
        lead_hz: Annotated[Optional[float], typer.Option("--lead-hz", help="Virtual law: cutoff of the low-pass on the lead's derivative [Hz] (0: none; default 100).")] = None,
        name: Annotated[Optional[str], typer.Option("--name", help="Observer file name (default: obs-<UTC time>).")] = None,
        no_activate: Annotated[bool, typer.Option("--no-activate", help="Write the file without making it the active one.")] = False,
        plot: Annotated[bool, typer.Option("--plot", help="Write the pole map and the force-estimate response under the reports dir.")] = False,
        device_file: DeviceFileOption = None,
        json_out: JsonOption = False,
    ) -> None:
        """Place the observer poles (ch 5-1), design filter B (eq 5-3), store them as the active
        observer, and print the predicted rendered dynamics of the thesis' mass test."""
        c = ctx_obj(ctx)
        if estimator in ("thesis", "momentum", "kalman") and law in ("thesis", "virtual"):  # (others: named below)
            _check_options_used(ctx, estimator, law)
        spec = resolve_device("sim", device_file, c)
        _check_design_options(spec.params.sample_time, theta_hz=theta_hz, xy_hz=xy_hz, zeta=zeta, filter_hz=filter_hz,
                              filter_zeta=filter_zeta, filter_mode=filter_mode)
        import math

        from munin_cli.errors import InputError

        if kalman_q_w is not None and not (math.isfinite(kalman_q_w) and kalman_q_w > 0):
            raise InputError(f"--kalman-q-w: expected a random-walk intensity > 0 N/sqrt(s), got {kalman_q_w:g}")
        from munin_cli.progress import Progress

        with Progress("place-observer", phase="placing the poles and predicting" + (", then the plots" if plot else "")):
            r = place_observer(
                spec.params,
                c.observers_dir,
                c.reports_dir,
                theta_hz=theta_hz,
                xy_hz=xy_hz,
                zeta=zeta,
                filter_hz=filter_hz,
                filter_zeta=filter_zeta,
                filter_mode=filter_mode,
                name=name,
                activate=not no_activate,
                plot=plot,
                estimator=estimator,
                law=law,
                kalman_q_w=None if kalman_q_w is None else (0.0025 * kalman_q_w, kalman_q_w, kalman_q_w),
                current_noise_A=current_noise,
                inner_hz=None if inner_hz is None else (0.5 * inner_hz, inner_hz, inner_hz),
                inner_zeta=inner_zeta,
                lead_s="auto" if lead is None else lead,
                lead_hz=lead_hz,
            )
        if json_out:
            print_json(r)
        else:
            _print_human(r)
