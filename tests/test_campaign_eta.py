"""The campaign's ETA: its steps weighted by their expected wall time (munin_cli.jobs.costs),
not by their simulated seconds, and extrapolated from the work done in this process only
(a resumed campaign's skipped steps are not work done at this speed). Fake clock, fake steps
that take the wall times measured on the default campaign."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: wall seconds of the default campaign's steps (simulator, one worker, 2-core machine,
#: 2026-12-24; as in munin_cli/jobs/costs.py) and of its report
MEASURED = {"friction": 2.6, "observer": 0.6, "step": 14.2, "spring": 1.8, "mass": 8.0}
REPORT_S = 0.4


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_eta_extrapolates_only_the_work_done_here():
    from munin_cli.progress import ETA_BASIS, Progress

    clock = FakeClock()
    p = Progress("job", mode_="off", clock=clock, done_before=0.5)
    clock.t += 10.0
    p.update(fraction=0.5 + ETA_BASIS / 2)
    assert p.eta() is None and "ETA" not in p.status()  # no basis yet
    p.update(fraction=0.6)  # 0.1 of the job in 10 s: 0.4 left is 40 s (not 10 * 0.4 / 0.6)
    assert p.eta() == pytest.approx(40.0)
    assert p.status() == "job: 60 %, 10.0 s elapsed, ETA 40.0 s"
    p.update(fraction=1.0)
    assert p.eta() is None

    q = Progress("job", mode_="off", clock=clock)
    with q.part(0.2, 0.5):  # a step of half the job, after a fifth
        q.update(fraction=0.6)  # the whole: 0.2 + 0.5 * 0.6 = 0.5
        clock.t += 5.0
        assert q.eta() == pytest.approx(5.0)


@pytest.fixture
def fake_campaign(tmp_path, monkeypatch):
    """``run(**kw)``: run_campaign on the default campaign file with fake steps that advance a
    fake clock by the measured wall times; returns [(step, ETA at its start, true time left)]."""
    import time as _time

    from munin_cli import progress as progress_mod
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.jobs import campaign as jc

    clock = FakeClock()
    monkeypatch.setattr(_time, "perf_counter", clock)  # progress, step wall times
    monkeypatch.setitem(progress_mod._MODE, "mode", "off")
    made = []

    class Recorded(progress_mod.Progress):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(self)

    monkeypatch.setattr(progress_mod, "Progress", Recorded)
    seen: list = []
    order = list(MEASURED)

    def left_from(kind):
        return sum(MEASURED[k] for k in order[order.index(kind):]) + REPORT_S

    def step(kind):
        def fn(_step, _state):
            seen.append((kind, made[-1].eta(), left_from(kind)))
            clock.t += MEASURED[kind]
            return {}

        return fn

    def report(*_a):
        seen.append(("report", made[-1].eta(), REPORT_S))
        clock.t += REPORT_S
        return {"report": "", "baseline": "", "changed": {}, "compared": {}, "untested": {}}

    monkeypatch.setattr(jc, "_report", report)
    context = Context(data_dir=tmp_path / "data", reports_dir=tmp_path / "reports")
    spec = resolve_device("sim")

    def run(**kw):
        seen.clear()
        jc.run_campaign(context, spec, REPO / "protocols" / "campaign.toml", functions={k: step(k) for k in order}, **kw)
        return list(seen)

    return run


def test_campaign_eta_from_its_first_step_on_is_within_30_percent(fake_campaign):
    seen = fake_campaign()
    assert [k for k, _, _ in seen] == ["friction", "observer", "step", "spring", "mass", "report"]
    assert seen[0][1] is None  # nothing done yet: no ETA
    for kind, eta, left in seen[1:]:
        assert eta is not None, kind
        assert eta == pytest.approx(left, rel=0.3), (kind, eta, left)


def test_resumed_campaign_eta_leaves_out_the_skipped_steps(fake_campaign):
    fake_campaign(max_steps=2)  # friction and observer done, then stopped
    seen = fake_campaign(resume=True)
    assert [k for k, _, _ in seen] == ["step", "spring", "mass", "report"]
    assert seen[0][1] is None  # nothing done in this process yet
    for kind, eta, left in seen[1:]:
        assert eta is not None and eta == pytest.approx(left, rel=0.3), (kind, eta, left)
