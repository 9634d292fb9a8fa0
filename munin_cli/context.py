"""Global options shared by every command (``--data-dir``, ``--reports-dir``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Context:
    data_dir: Path
    reports_dir: Path

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"

    @property
    def friction_dir(self) -> Path:
        return self.data_dir / "friction"

    @property
    def observers_dir(self) -> Path:
        return self.data_dir / "observers"
