"""Expected wall time of the parts of a job, for the shares of its progress and so its ETA.

A job's ETA is its elapsed time times (work left / work done since it started), the work
counted in these expected seconds (:class:`munin_cli.progress.Progress`), so the ETA is as
honest as their ratios: a campaign's steps differ by far more than their simulated seconds
say (a friction table and a report cost seconds of plotting whatever the runs simulated; the
step validation's 180 short runs cost more to report than to run). Only the ratios matter;
the ETA scales them by the speed the job shows.

The numbers were measured on the simulator with the compiled kernels, one worker, on a 2-core
machine (2026-12-24: the default campaign, 27.6 s: friction 2.6 s, observer 0.6 s, step 14.2 s
= 5.4 s runs + 8.8 s report, spring 1.8 s, mass 8.0 s = 4.9 + 3.0 s, campaign report 0.4 s;
and the tests' short campaign); they give every step of both within about 30 %. On hardware
a run lasts its planned time.
"""

from __future__ import annotations

#: simulating one second of a validation run, per worker (about 50x real time)
SIM_S_PER_S = 0.02
#: simulating one second of a bandwidth run (the multisine wrench), per worker: about ten times a
#: validation run's (2026-12-24: the default file's two 43 s runs in 9-10 s on 2 workers)
BANDWIDTH_SIM_S_PER_S = 0.2
#: simulating one second of a friction run (decoupled joints, in the client process)
FRICTION_SIM_S_PER_S = 0.015
#: a validation report: fixed part, per run (its rows and traces), per second of log read and analysed
REPORT_S, REPORT_S_PER_RUN, REPORT_S_PER_LOG_S = 0.4, 0.03, 0.008
#: analysing a run again (a campaign report's baseline): per run, per second of log
ANALYSIS_S_PER_RUN, ANALYSIS_S_PER_LOG_S = 0.005, 0.008
#: the friction table, its fit and report
FRICTION_TABLE_S = 1.4
#: placing the observer and predicting its rendered dynamics
OBSERVER_S = 0.6
#: the campaign report (its own analyses are kept from its steps), and its comparison with a baseline
CAMPAIGN_REPORT_S, BASELINE_S = 0.4, 0.2


def runs_s(sim_s: float, *, hardware: bool, workers: int = 1, per_s: float = SIM_S_PER_S) -> float:
    """Running plans of ``sim_s`` planned seconds: real time on hardware, else simulated on
    ``workers`` processes."""
    return float(sim_s) if hardware else per_s * float(sim_s) / max(1, int(workers))


def validation_s(n_runs: int, sim_s: float, *, hardware: bool, workers: int = 1, n_report: int | None = None,
                 report_sim_s: float | None = None) -> tuple[float, float]:
    """``(runs, report)`` of a validation of ``n_runs`` runs of ``sim_s`` seconds in all (the
    report reads ``n_report`` runs of ``report_sim_s``: also the ones kept from before)."""
    n_rep = n_runs if n_report is None else n_report
    rep_s = sim_s if report_sim_s is None else report_sim_s
    return (runs_s(sim_s, hardware=hardware, workers=workers),
            REPORT_S + REPORT_S_PER_RUN * n_rep + REPORT_S_PER_LOG_S * rep_s)


def friction_s(sim_s: float, *, hardware: bool) -> tuple[float, float]:
    """``(runs, table and report)`` of a friction identification of ``sim_s`` planned seconds."""
    return runs_s(sim_s, hardware=hardware, per_s=FRICTION_SIM_S_PER_S), FRICTION_TABLE_S


def analysis_s(n_runs: int, sim_s: float) -> float:
    """Reading and analysing ``n_runs`` logs of ``sim_s`` seconds in all again."""
    return ANALYSIS_S_PER_RUN * n_runs + ANALYSIS_S_PER_LOG_S * float(sim_s)


def run_share(runs: float, rest: float) -> float:
    """The runs' share of a job of these two parts (0.5 when both are 0)."""
    total = runs + rest
    return 0.5 if total <= 0 else runs / total


def workers_of(executor) -> int:
    """How many runs an executor runs at a time (1 for none or when it does not say)."""
    if executor is None:
        return 1
    n = getattr(executor, "_max_workers", None)  # concurrent.futures pools
    if n is None and hasattr(executor, "nthreads"):  # dask.distributed.Client
        try:
            n = sum(executor.nthreads().values())
        except Exception:  # a scheduler that does not answer: no parallelism assumed
            n = None
    try:
        return max(1, int(n or 1))
    except (TypeError, ValueError):
        return 1
