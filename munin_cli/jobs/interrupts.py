"""Ctrl-C in a job: one line saying what was saved and how to go on.

A job that is interrupted raises :class:`Interrupted` (a :class:`KeyboardInterrupt`, so every
``except KeyboardInterrupt`` still sees it: the campaign marks its step ``interrupted``) with
that line; the CLI prints ``munin: interrupted: <line>`` and exits 130."""

from __future__ import annotations


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, with what was saved and how to go on (``str(exc)``)."""

    def __init__(self, message: str = ""):
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:
        return self.message


def describe_runs(n_saved: int, n_total: int, runs_dir, *, partial: str = "") -> str:
    """``12 of 36 runs saved under data/runs (run 13 interrupted after 812 of 1500 samples)``"""
    text = f"{n_saved} of {n_total} run{'s' if n_total != 1 else ''} complete under {runs_dir}"
    return text + (f" ({partial})" if partial else "")
