"""Limits files: the stable gain region a Z-width map measured (``munin explore-limits``).

``<data-dir>/limits/<id>.toml`` with the axis, the desired masses ``md_kg`` and, per Md, the
allowed radius ``r_allowed`` along each ray angle ``phi_deg`` of the normalised plane
``(k, d) = (Md^-1 KPd / kp_ref, Md^-1 KDd / kd_ref)`` (the simulated boundary times the safety
share); ``<data-dir>/limits/active`` names the file the gain guard uses
(:func:`munin_cli.control.limits.enforce`). Written atomically; ids unique.
"""

from __future__ import annotations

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
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{limits_dir / ACTIVE}: names {lid!r}, which is not a limits file in {limits_dir}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a valid limits file ({exc})") from None
