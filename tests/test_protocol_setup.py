"""The validation setup: which friction table a protocol runs with."""

from __future__ import annotations

import pytest

from munin_cli.errors import InputError
from munin_cli.protocols.common import load_setup


def test_no_active_table_runs_without_friction_compensation(munin_device, tmp_path):
    setup = load_setup(munin_device, tmp_path / "data", profile="realistic")
    assert setup.friction is None and setup.friction_id == ""


def test_active_marker_naming_a_missing_table_is_an_error_not_no_table(munin_device, tmp_path):
    fdir = tmp_path / "data" / "friction"
    fdir.mkdir(parents=True)
    (fdir / "active").write_text("20260101T000000Z-friction-gone\n", encoding="utf-8")
    with pytest.raises(InputError, match="friction-gone"):
        load_setup(munin_device, tmp_path / "data", profile="realistic")
