"""Is an analysis window covered well enough by the logged samples? One rule for every analysis.

A hardware log misses ticks: states lost on the wire, stale ones skipped, ticks the host
released late on a machine without a real-time kernel (tens of ms under load). A window mean
(friction torque, spring hold) or a spectrum (mass test) does not need every tick; it needs
enough samples, spread over the whole window. The rule, for a window of ``expected`` ticks
``[k_start, k_end)`` of sample time ``Ts``:

- at least ``MIN_WINDOW_SAMPLES`` (20) samples and at least half of the window's ticks
  (``MIN_PRESENT_FRACTION``): a mean over fewer is a different measurement;
- no gap longer than ``MAX_GAP_FRACTION`` (a quarter) of the window, counting the stretches
  before the first and after the last present sample: with that, no part of the window longer
  than a quarter of it is unrepresented, so a torque or force that varies along the window
  (cogging, position-dependent friction, a slow drift) biases the mean by at most that share,
  and a run that ended early or started late is refused;
- an analysis may ask for a shorter limit in seconds (``max_gap_s``): the mass test
  interpolates gaps onto the tick grid for its spectrum and allows at most 1/20 of the period
  it measures.

The result records the missing fraction and the longest gap, so reports can show both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MIN_WINDOW_SAMPLES = 20
MIN_PRESENT_FRACTION = 0.5
MAX_GAP_FRACTION = 0.25

RULE = (
    f"a window is used when it has at least {MIN_WINDOW_SAMPLES} samples and at least "
    f"{MIN_PRESENT_FRACTION:.0%} of its ticks, and no run of missing ticks (at its start, inside, or at its "
    f"end) longer than {MAX_GAP_FRACTION:.0%} of the window"
)


@dataclass(frozen=True)
class Coverage:
    """How the samples cover one window (tick indices ``[k_start, k_end)``)."""

    n: int
    expected: int
    max_gap_ticks: int
    allowed_gap_ticks: int
    sample_time_s: float

    @property
    def missing_fraction(self) -> float:
        return 1.0 - self.n / self.expected if self.expected > 0 else math.nan

    @property
    def max_gap_s(self) -> float:
        return self.max_gap_ticks * self.sample_time_s

    @property
    def ok(self) -> bool:
        return (
            self.n >= MIN_WINDOW_SAMPLES
            and self.n >= MIN_PRESENT_FRACTION * self.expected
            and self.max_gap_ticks <= self.allowed_gap_ticks
        )

    def problem(self) -> str:
        """Why the window is refused ('' when it is not)."""
        if self.n < MIN_WINDOW_SAMPLES or self.n < MIN_PRESENT_FRACTION * self.expected:
            need = max(MIN_WINDOW_SAMPLES, math.ceil(MIN_PRESENT_FRACTION * self.expected))
            return f"{self.n} of {self.expected} samples, at least {need} needed"
        if self.max_gap_ticks > self.allowed_gap_ticks:
            return (
                f"{self.max_gap_ticks} consecutive ticks ({self.max_gap_s * 1e3:.0f} ms) missing, at most "
                f"{self.allowed_gap_ticks} ({self.allowed_gap_ticks * self.sample_time_s * 1e3:.0f} ms) allowed"
            )
        return ""


def window_coverage(
    k: np.ndarray, k_start: int, k_end: int, sample_time_s: float, *, max_gap_s: float | None = None
) -> Coverage:
    """Coverage of the window ``[k_start, k_end)`` by the sorted tick indices ``k`` present in
    the log (indices outside the window are ignored)."""
    expected = int(k_end - k_start)
    inside = k[(k >= k_start) & (k < k_end)]
    n = int(inside.size)
    if n:
        edges = np.concatenate(([k_start - 1], inside, [k_end]))
        max_gap = int(np.max(np.diff(edges)) - 1)
    else:
        max_gap = expected
    allowed = int(math.floor(MAX_GAP_FRACTION * expected))
    if max_gap_s is not None:
        allowed = min(allowed, int(math.floor(max_gap_s / sample_time_s + 1e-9)))
    return Coverage(n, expected, max_gap, allowed, float(sample_time_s))


def tick_indices(t_s: np.ndarray, sample_time_s: float, t0_s: float = 0.0) -> np.ndarray:
    """The tick index of each sample time (``round((t - t0) / Ts)``)."""
    return np.rint((np.asarray(t_s, dtype=float) - t0_s) / sample_time_s).astype(np.int64)
