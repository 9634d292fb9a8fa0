"""Limits files: the stable gain region a Z-width map measured (``munin explore-limits``).

``<data-dir>/limits/<id>.toml`` with the axis, the desired masses ``md_kg`` and, per Md, the
allowed radius ``r_allowed`` along each ray angle ``phi_deg`` of the normalised plane
``(k, d) = (Md^-1 KPd / kp_ref, Md^-1 KDd / kd_ref)`` (the simulated boundary times the safety
share); ``<data-dir>/limits/active`` names the file the gain guard uses
(:func:`munin_cli.control.limits.enforce`). Written atomically; ids unique.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any, Mapping

from munin_cli.errors import InputError

ACTIVE = "active"


def save(limits_dir: Path, data: Mapping[str, Any], *, activate: bool = True) -> Path:
    from munin_cli import logs

    limits_dir = Path(limits_dir)
    limits_dir.mkdir(parents=True, exist_ok=True)
    base = logs.make_run_id("limits", str(data.get("axis", "")), logs.utc_now())
    lid, n = base, 1
    while True:
        try:
            fd = os.open(limits_dir / f"{lid}.toml", os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            os.close(fd)
            break
        except FileExistsError:
            n += 1
            lid = f"{base}-{n}"
    path = limits_dir / f"{lid}.toml"
    logs.write_atomic(path, logs.dumps_toml({"limits_id": lid, **dict(data)}).encode("utf-8"))
    if activate:
        logs.write_atomic(limits_dir / ACTIVE, (lid + "\n").encode("utf-8"))
    return path


def load_active(limits_dir: Path) -> dict | None:
    """The active limits file's contents, or None when there is none."""
    limits_dir = Path(limits_dir)
    try:
        lid = (limits_dir / ACTIVE).read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        return None
    path = limits_dir / f"{lid}.toml"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{limits_dir / ACTIVE}: names {lid!r}, which is not a limits file in {limits_dir}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a valid limits file ({exc})") from None
    check(data, path)
    return data


def _numbers(v) -> bool:
    return isinstance(v, list) and all(isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in v)


def check(data: Mapping[str, Any], path) -> None:
    """The keys the gain guard reads, with their shapes and ranges: :class:`InputError` naming
    the file and the key (a hand-edited or damaged limits file is one line, not a traceback)."""
    def bad(key: str, expected: str) -> InputError:
        return InputError(f"{path}: key '{key}': expected {expected}, got {data.get(key)!r}")

    for key in ("axis", "md_kg", "phi_deg", "r_allowed", "kp_ref", "kd_ref"):
        if key not in data:
            raise InputError(f"{path}: key '{key}': missing (not a limits file of the Z-width map)")
    if data["axis"] not in ("x", "y"):
        raise bad("axis", "x or y")
    md, phi, r = data["md_kg"], data["phi_deg"], data["r_allowed"]
    if not (_numbers(md) and md and all(m > 0 for m in md) and len(set(md)) == len(md)):
        raise bad("md_kg", "a list of distinct desired masses > 0 kg")
    if not (_numbers(phi) and phi and all(0.0 <= a <= 90.0 for a in phi) and all(a < b for a, b in zip(phi, phi[1:]))):
        raise bad("phi_deg", "a list of increasing ray angles in [0, 90] deg")
    if not (isinstance(r, list) and len(r) == len(md) and all(_numbers(row) and len(row) == len(phi) and all(e >= 0 for e in row)
                                                              for row in r)):
        raise bad("r_allowed", f"{len(md)} lists (one per md_kg) of {len(phi)} radii >= 0 (one per phi_deg)")
    for key in ("kp_ref", "kd_ref"):
        v = data[key]
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
            raise bad(key, "a number > 0")
    if "observer" in data and not isinstance(data["observer"], str):
        raise bad("observer", "an observer name")
