"""Campaign: the batch a lab reruns after a change (friction, observer, step, spring, mass).

A campaign file (``protocols/campaign.toml``) names the steps in order and each step's
settings. :func:`plan` turns it into :class:`CampaignStep` items, no I/O. :func:`run` executes
them with step functions supplied by the caller (the CLI layer: friction identification,
observer placement, the three validations), writing the campaign's state file
``<data-dir>/campaigns/<id>/state.toml`` after every step (atomically), so that ``--resume``
skips the steps already done. A step function takes ``(step, context)`` and returns a small
mapping of outputs (ids, folders, numbers) that goes into the state file; later steps and the
campaign report read those outputs.
"""

from __future__ import annotations

import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from munin_cli.progress import count
from munin_cli.errors import InputError
from munin_cli.protocols.common import Reader, read_protocol_file

NAME = "campaign"
STEP_KINDS = ("friction", "observer", "step", "spring", "mass")
STATE_FILE = "state.toml"
_KEYS = ("name", "profile", "seed", "steps", "baseline", "friction", "observer", "step", "spring", "mass", "tag", "repeats")
DEFAULT_REPEATS = 5
_STEP_KEYS = {
    "friction": ("protocol_file",),
    "observer": ("theta_hz", "xy_hz", "zeta", "filter_hz", "filter_zeta", "filter_mode", "estimator", "law"),
    "step": ("protocol_file",),
    "spring": ("protocol_file",),
    "mass": ("protocol_file",),
}


@dataclass(frozen=True)
class CampaignStep:
    index: int
    kind: str
    settings: Mapping[str, Any]


@dataclass(frozen=True)
class CampaignConfig:
    source: str
    text: str
    profile: str
    seed: int
    steps: tuple[CampaignStep, ...]
    baseline: str  # "previous", "none" or a campaign id
    tag: str = ""
    repeats: int = DEFAULT_REPEATS  # runs per condition of every validation step


def parse(data: Mapping, source: str = "<memory>", text: str = "", base_dir: Path | None = None) -> CampaignConfig:
    r = Reader(source)
    r.no_unknown(data, _KEYS)
    kinds = data.get("steps", list(STEP_KINDS))
    if not isinstance(kinds, list) or not kinds or any(k not in STEP_KINDS for k in kinds) or len(set(kinds)) != len(kinds):
        raise r.fail("steps", f"a non-empty list of distinct steps from {', '.join(STEP_KINDS)}", kinds)
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise r.fail("seed", "an integer >= 0", seed)
    profile = data.get("profile", "realistic")
    if not isinstance(profile, str):
        raise r.fail("profile", "a profile name", profile)
    baseline = data.get("baseline", "previous")
    if not isinstance(baseline, str) or not baseline:
        raise r.fail("baseline", "'previous', 'none' or a campaign id", baseline)
    repeats = r.integer(data, "repeats", default=DEFAULT_REPEATS, lo=1, hi=1000)
    tag = data.get("tag", "")
    if not isinstance(tag, str) or (tag and not all(c.isalnum() or c in "-_" for c in tag)):
        raise r.fail("tag", "letters, digits, '-' or '_'", tag)
    steps = []
    for i, kind in enumerate(kinds):
        tbl = data.get(kind, {})
        if not isinstance(tbl, Mapping):
            raise r.fail(kind, "a table")
        r.no_unknown(tbl, _STEP_KEYS[kind], f"{kind}.")
        settings = dict(tbl)
        if "protocol_file" in settings:
            pf = settings["protocol_file"]
            if not isinstance(pf, str) or not pf:
                raise r.fail(f"{kind}.protocol_file", "a path", pf)
            p = Path(pf)
            if not p.is_absolute() and base_dir is not None and not p.exists() and (base_dir / p).exists():
                p = base_dir / p
            settings["protocol_file"] = str(p)
        if kind == "observer":
            for k in ("theta_hz", "xy_hz", "zeta", "filter_hz", "filter_zeta"):
                if k in settings:
                    r.number(settings, k, positive=True, prefix="observer.")
            from munin_cli.control.observer import ESTIMATORS, LAWS

            for k, allowed in (("estimator", ESTIMATORS), ("law", LAWS)):
                if k in settings and settings[k] not in allowed:
                    raise r.fail(f"observer.{k}", "one of " + ", ".join(allowed), settings[k])
        steps.append(CampaignStep(i, kind, settings))
    for k in STEP_KINDS:
        if k in data and k not in kinds:
            raise r.fail(k, "a step listed in 'steps' (its settings are given but the step is not run)")
    return CampaignConfig(source=source, text=text, profile=profile, seed=seed, steps=tuple(steps), baseline=baseline, tag=tag,
                          repeats=repeats)


def load_config(path: str | Path) -> CampaignConfig:
    data, text = read_protocol_file(path, NAME)
    path = Path(path)
    return parse(data, str(path), text, base_dir=path.resolve().parent.parent)


def parse_text(text: str, source: str) -> CampaignConfig:
    """The config of a campaign's recorded file contents (state.toml ``file_contents``)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None
    p = Path(source)
    return parse(data, source, text, base_dir=p.resolve().parent.parent)


def plan(cfg: CampaignConfig) -> tuple[CampaignStep, ...]:
    return cfg.steps


# ----------------------------------------------------------------------------- state
def campaigns_dir(data_dir: str | Path) -> Path:
    return Path(data_dir) / "campaigns"


def read_state(cdir: Path) -> dict:
    """A campaign's state; a missing, binary, non-UTF-8 or invalid file is an InputError naming it."""
    from munin_cli.logs import read_toml_file

    return read_toml_file(Path(cdir) / STATE_FILE, "campaign state file")


def write_state(cdir: Path, state: Mapping) -> None:
    from munin_cli.logs import dumps_toml, write_atomic

    write_atomic(Path(cdir) / STATE_FILE, dumps_toml(state).encode("utf-8"), what="writing the campaign state")


def _scan(data_dir: str | Path) -> tuple[list[dict], list[tuple[Path, str]]]:
    """``(states, unreadable)``: every readable campaign state (sorted by id, oldest first) and
    the campaign folders whose state file cannot be read (binary, not UTF-8, not TOML, no
    ``campaign_id`` of its folder's name), with the reason."""
    d = campaigns_dir(data_dir)
    if not d.is_dir():
        return [], []
    out, bad = [], []
    for c in sorted(d.iterdir()):
        f = c / STATE_FILE
        if not (f.is_file() or f.is_dir()):
            continue
        try:
            st = read_state(c)
        except InputError as exc:
            bad.append((c, str(exc)))
            continue
        if st.get("campaign_id") != c.name:
            bad.append((c, f"{f}: key 'campaign_id': expected {c.name!r}, got {st.get('campaign_id', 'nothing')!r}"))
            continue
        out.append(st)
    return out, bad


def list_campaigns(data_dir: str | Path, *, warn_unreadable: bool = False) -> list[dict]:
    """Every campaign's state (sorted by id, oldest first). A state file that cannot be read is
    left out, with one warning naming it when ``warn_unreadable``."""
    from munin_cli.errors import warn

    out, bad = _scan(data_dir)
    if warn_unreadable:
        for _, why in bad:
            warn(f"{why}: campaign skipped (its state cannot be read)")
    return out


def steps_done(state: Mapping) -> bool:
    """Every step of the campaign is done (its report may still be missing)."""
    steps = state.get("steps", {})
    order = state.get("order", [])
    return bool(order) and all(steps.get(k, {}).get("status") == "done" for k in order)


def is_complete(state: Mapping) -> bool:
    """Every step done and the campaign report written: a campaign whose report failed is not
    complete (``--resume`` builds it, skipping the done steps)."""
    return steps_done(state) and bool(state.get("report"))


def new_campaign(data_dir: str | Path, cfg: CampaignConfig, *, stores: Mapping[str, str] | None = None,
                 backend: str = "sim") -> tuple[Path, dict]:
    """Create the campaign's folder (a unique id, claimed by an exclusive mkdir) and its state;
    ``stores``: the observer and friction table ids active now, pinned for its steps;
    ``backend``: "sim" or "udp" (the seed drives the runs' noise only on the simulator)."""
    from munin_cli import logs

    when = logs.utc_now()
    cid = logs.make_run_id("campaign", cfg.tag or None, when)
    root = campaigns_dir(data_dir)
    root.mkdir(parents=True, exist_ok=True)
    base, n = cid, 1
    while True:
        try:
            (root / cid).mkdir()
            break
        except FileExistsError:
            n += 1
            cid = f"{base}-{n}"
    state = {
        "campaign_id": cid,
        "file": cfg.source,
        "file_contents": cfg.text,
        "profile": cfg.profile,
        "seed": cfg.seed,
        "backend": backend,
        "repeats": cfg.repeats,
        "baseline": cfg.baseline,
        "stores": dict(stores or {}),
        "started_utc": logs.utc_text(when),
        "order": [s.kind for s in cfg.steps],
        "steps": {s.kind: {"status": "pending"} for s in cfg.steps},
    }
    write_state(root / cid, state)
    return root / cid, state


def find_resumable(data_dir: str | Path, source: str | None = None) -> tuple[Path, dict] | None:
    """The newest campaign that is not complete (from the same file if given)."""
    for st in reversed(list_campaigns(data_dir, warn_unreadable=True)):
        if is_complete(st):
            continue
        if source is not None and Path(st.get("file", "")).resolve() != Path(source).resolve():
            continue
        return campaigns_dir(data_dir) / st["campaign_id"], st
    return None


def find_campaign(data_dir: str | Path, ref: str) -> tuple[Path, dict] | None:
    """A campaign by id or unique id prefix (InputError when ambiguous, or naming the state
    file when the campaign asked for cannot be read)."""
    states, bad = _scan(data_dir)
    matches = [st for st in states if str(st.get("campaign_id", "")).startswith(ref)]
    exact = [st for st in matches if st.get("campaign_id") == ref]
    asked = [why for c, why in bad if c.name == ref] or [why for c, why in bad if c.name.startswith(ref)]
    if asked and not exact:
        raise InputError(f"{asked[0]}; cannot use campaign {ref!r}")
    if exact:
        matches = exact
    if len(matches) > 1:
        raise InputError(f"campaign {ref!r}: matches {len(matches)} campaigns; give more of the id")
    if not matches:
        return None
    return campaigns_dir(data_dir) / matches[0]["campaign_id"], matches[0]


def find_baseline(data_dir: str | Path, cfg_baseline: str, state: Mapping) -> dict | None:
    """The baseline campaign's state: ``previous``, the newest *complete* campaign that
    finished before this one started; a given id; or None (``none``)."""
    if cfg_baseline == "none":
        return None
    current_id = state.get("campaign_id", "")
    camps = [c for c in list_campaigns(data_dir) if c.get("campaign_id") != current_id]
    if cfg_baseline == "previous":
        started = str(state.get("started_utc", ""))
        done = [c for c in camps if is_complete(c) and str(c.get("finished_utc", "")) and str(c.get("finished_utc", "")) <= started]
        done.sort(key=lambda c: str(c.get("finished_utc", "")))
        return done[-1] if done else None
    return _baseline_by_id(data_dir, cfg_baseline, str(state.get("file", "") or "campaign file"), current_id)


def check_baseline(data_dir: str | Path, cfg: CampaignConfig, current_id: str = "") -> None:
    """A baseline given by id names one campaign under ``data_dir`` (InputError naming the
    campaign file and key ``baseline`` otherwise): checked with the rest of the file, before
    the first step, not when the report is built at the end."""
    if cfg.baseline not in ("previous", "none"):
        _baseline_by_id(data_dir, cfg.baseline, cfg.source, current_id)


def _baseline_by_id(data_dir: str | Path, ref: str, source: str, current_id: str) -> dict:
    try:
        found = find_campaign(data_dir, ref)
    except InputError as exc:  # ambiguous prefix, unreadable state
        raise InputError(f"{source}: key 'baseline': {exc}") from None
    if found is None or found[1].get("campaign_id") == current_id:
        raise InputError(f"{source}: key 'baseline': expected 'previous', 'none' or the id of a campaign under "
                         f"{campaigns_dir(data_dir)}, got {ref!r} (no such campaign)")
    return found[1]


def discard(data_dir: str | Path, ref: str) -> str:
    """Delete a campaign's folder (its state; the runs, tables and reports it made stay)."""
    import shutil

    named = campaigns_dir(data_dir) / ref
    if ref not in ("", ".", "..") and "/" not in ref and (named / STATE_FILE).exists():  # by its id: also one whose state is damaged
        shutil.rmtree(named)
        return ref
    found = find_campaign(data_dir, ref)
    if found is None:
        raise InputError(f"campaign {ref!r}: no such campaign under {campaigns_dir(data_dir)}")
    cdir, st = found
    shutil.rmtree(cdir)
    return str(st.get("campaign_id", cdir.name))


class StopCampaign(Exception):
    """Raised by :func:`run` after ``max_steps`` steps (the campaign stays resumable)."""


def run(
    cdir: Path,
    state: dict,
    steps: Sequence[CampaignStep],
    functions: Mapping[str, Callable[[CampaignStep, dict], Mapping[str, Any]]],
    *,
    max_steps: int | None = None,
    on_step: Callable[[CampaignStep, str, Mapping], None] | None = None,
) -> dict:
    """Run the steps not yet done, in order, saving the state after each. ``on_step(step,
    event, info)`` with event "skip", "start" or "done". ``max_steps``: stop (raise
    :class:`StopCampaign`) once that many steps ran in this call."""
    from munin_cli import logs

    ran = 0
    for step in steps:
        rec = state["steps"].setdefault(step.kind, {"status": "pending"})
        if rec.get("status") == "done":
            if on_step:
                on_step(step, "skip", rec)
            continue
        if max_steps is not None and ran >= max_steps:
            state["stopped_utc"] = logs.utc_text(logs.utc_now())
            write_state(cdir, state)
            raise StopCampaign(f"stopped after {count(ran, 'step')} (--max-steps)")
        if on_step:
            on_step(step, "start", rec)
        rec.update({"status": "running", "started_utc": logs.utc_text(logs.utc_now())})
        write_state(cdir, state)
        t0 = time.perf_counter()
        try:
            outputs = dict(functions[step.kind](step, state))
        except KeyboardInterrupt:
            rec.update({"status": "interrupted", "error": "", "wall_s": time.perf_counter() - t0})
            write_state(cdir, state)
            raise
        except BaseException as exc:
            rec.update({"status": "failed", "error": f"{type(exc).__name__}: {exc}"[:500], "wall_s": time.perf_counter() - t0})
            write_state(cdir, state)
            raise
        started = rec.get("started_utc", "")
        rec.clear()
        rec.update({"status": "done", "started_utc": started, "finished_utc": logs.utc_text(logs.utc_now()), "wall_s": time.perf_counter() - t0,
                    "outputs": outputs})
        write_state(cdir, state)
        ran += 1
        if on_step:
            on_step(step, "done", rec)
    if ran or not state.get("finished_utc"):  # (a resume that only builds the report keeps when the steps finished)
        state["finished_utc"] = logs.utc_text(logs.utc_now())
        write_state(cdir, state)
    return state
