"""Which friction table a validation runs with (the engine's store selection)."""

from __future__ import annotations

import pytest

from munin_cli.engine import active_friction_table


def test_no_active_table_runs_without_friction_compensation(tmp_path):
    assert active_friction_table(tmp_path / "data") == ""


def test_active_marker_naming_a_missing_table_is_an_error_not_no_table(tmp_path):
    from munin_cli.errors import InputError

    fdir = tmp_path / "data" / "friction"
    fdir.mkdir(parents=True)
    (fdir / "active").write_text("20260101T000000Z-friction-gone\n", encoding="utf-8")
    with pytest.raises(InputError, match="friction-gone"):
        active_friction_table(tmp_path / "data")
