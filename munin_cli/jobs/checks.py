"""Checks the jobs make before they run: does the friction table a run will compensate with
come from the device, device file and simulator profile that is about to run?

A table identified on another truth profile (``ideal`` has no friction at all), another device
file or the hardware instead of the simulator compensates friction the plant does not have:
the handle then oscillates or drifts, and nothing in the run says why. The jobs print one
``munin: warning:`` line per mismatch before the run starts; the run still happens (a lab may
want exactly that comparison)."""

from __future__ import annotations

from pathlib import Path

#: the simulator truth profile every command runs when none is given
DEFAULT_PROFILE = "realistic"


def friction_table_mismatches(table_meta: dict, device, *, device_name: str = "") -> list[str]:
    """What differs between where a friction table was identified (its ``meta.toml``) and
    the device of a plan (:class:`munin_cli.plan.DevicePlan`): a list of short phrases, empty
    when they agree. ``device_name``: the device file's ``name`` (the plan has only the file)."""
    out = []
    backend = str(table_meta.get("backend", "sim") or "sim")
    run_backend = "udp" if device.is_hardware else "sim"
    if (backend == "hardware") != (run_backend == "udp"):
        where = "the hardware" if backend == "hardware" else "the simulator"
        now = f"the hardware at udp://{device.address}" if device.is_hardware else f"the simulator (profile {device.profile})"
        out.append(f"identified on {where}, this run is on {now}")
    elif run_backend == "sim":
        prof = str(table_meta.get("profile", "") or "")
        if prof and prof != device.profile:
            out.append(f"identified on simulator profile {prof!r}, this run simulates profile {device.profile!r}")
    dev = table_meta.get("device", {})
    if isinstance(dev, dict):
        name, sha, file = str(dev.get("name", "") or ""), str(dev.get("sha256", "") or ""), str(dev.get("file", "") or "")
        if device_name and name and name != device_name:
            out.append(f"identified on device {name!r}, this run is on device {device_name!r}")
        elif sha and device.device_sha256 and sha != device.device_sha256:
            same_file = file and device.device_file and Path(file).resolve() == Path(device.device_file).resolve()
            what = f"device file {file} has changed since" if same_file else f"identified with device file {file or '?'}"
            out.append(f"{what} (sha256 {sha[:12]} then, {device.device_sha256[:12]} now: {device.device_file})")
    return out


def warn_friction_table(data_dir, table_id: str, device, *, device_name: str = "", stream=None,
                        alternatives: str = "activate another table (munin friction activate ID)") -> list[str]:
    """Print one ``munin: warning:`` line if the friction table ``table_id`` (in
    ``<data_dir>/friction``) was identified on another profile, device file or device than
    ``device`` (a :class:`munin_cli.plan.DevicePlan`), saying how to fix it (``alternatives``:
the caller's other ways out); returns the warning lines (empty when
    they agree or when there is no table)."""
    import sys

    if not table_id:
        return []
    from munin_cli import friction_store

    st = friction_store.load(Path(data_dir) / "friction", table_id)
    diffs = friction_table_mismatches(st.meta, device, device_name=device_name)
    if not diffs:
        return []
    if device.is_hardware:
        fix = "identify the friction on this device (munin identify-friction --device udp://...)"
    else:
        fix = f"identify the friction on this profile (munin identify-friction --profile {device.profile})"
    line = (f"friction table {st.id} does not match this run: {'; '.join(diffs)}; its compensation will not match the "
            f"plant's friction: {fix}, or {alternatives}")
    print(f"munin: warning: {line}", file=stream or sys.stderr, flush=True)
    return [line]
