"""Statistics of repeated runs: summaries with confidence intervals, and verdicts that a result
changed against a baseline.

Summary (:func:`summarize`): per condition (the rows of a results table) and measured quantity,
the mean over the repeats, the sample standard deviation (ddof 1), ``n``, and the 95 %
confidence interval of the mean from Student's t with ``n - 1`` degrees of freedom. Columns:
``<q>`` (the mean, so a table with one repeat reads as before), ``<q>_std``, ``<q>_n``,
``<q>_ci95_lo``, ``<q>_ci95_hi``.

Verdict (:func:`compare`): for each condition and quantity, the difference of the means (this
campaign minus the baseline) with its 95 % confidence interval and Welch's t-test (unequal
variances, Welch-Satterthwaite degrees of freedom); the p-values of one comparison (every
condition and quantity of one table) are corrected together by Holm's step-down method. A
quantity has **changed** only when its corrected p-value is below ``ALPHA`` (0.05) **and** the
difference is larger than the practically relevant difference stated for that quantity (an
absolute ``abs`` and/or a relative ``rel`` share of the baseline mean, both to be exceeded
when both are given). A condition changed when any of its quantities did. Where either side
has fewer than two repeats (or no spread at all) there is no test: the verdict is "not
tested" (not changed), and the report says so.

Holm's method controls the family-wise error rate: with nothing changed, the chance that any
row of a comparison is flagged is at most ``ALPHA``, however many rows it has.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

ALPHA = 0.05
CI_LEVEL = 0.95
TEST = "Welch's t-test, Holm-corrected over the rows and quantities of the comparison"


@dataclass(frozen=True)
class MinDifference:
    """The practically relevant difference of one quantity: changed only if ``|d| > abs``
    (when given) and ``|d| > rel * |baseline mean|`` (when given)."""

    abs: float | None = None
    rel: float | None = None

    def exceeded(self, d: float, base_mean: float) -> bool:
        if not math.isfinite(d):
            return False
        ok = True
        if self.abs is not None:
            ok &= abs(d) > self.abs
        if self.rel is not None:
            ok &= abs(d) > self.rel * abs(base_mean)
        return bool(ok)

    def text(self) -> str:
        parts = []
        if self.abs is not None:
            parts.append(f"|d| > {self.abs:g}")
        if self.rel is not None:
            parts.append(f"|d| > {100 * self.rel:g} % of the baseline")
        return " and ".join(parts) or "any difference"


def parse_min_differences(tbl: Mapping[str, Any], reader, prefix: str, allowed: Sequence[str]) -> dict[str, MinDifference]:
    """``[compare]`` of a protocol file: ``<quantity> = { abs = X, rel = Y }`` per quantity."""
    reader.no_unknown(tbl, allowed, prefix)
    out = {}
    for q, spec in tbl.items():
        if not isinstance(spec, Mapping) or not spec:
            raise reader.fail(prefix + q, "a table with abs and/or rel (the practically relevant difference)", spec)
        reader.no_unknown(spec, ("abs", "rel"), f"{prefix}{q}.")
        a = reader.number(spec, "abs", nonneg=True, prefix=f"{prefix}{q}.") if "abs" in spec else None
        r = reader.number(spec, "rel", nonneg=True, prefix=f"{prefix}{q}.") if "rel" in spec else None
        out[q] = MinDifference(a, r)
    return out


def t_quantile(df: float, level: float = CI_LEVEL) -> float:
    """Student's t two-sided quantile (``scipy.stats.t.ppf(0.5 + level / 2, df)``, the same
    numbers through ``scipy.special``, whose import costs a tenth of ``scipy.stats``')."""
    from scipy import special

    return float(special.stdtrit(df, 0.5 + level / 2))


def summarize(runs: pd.DataFrame, keys: Sequence[str], quantities: Sequence[str]) -> pd.DataFrame:
    """One row per condition (``keys``) with mean, std, n and 95 % CI of each quantity."""
    if runs.empty:
        return runs.copy()
    rows = []
    for key, g in runs.groupby(list(keys), sort=False, dropna=False):
        key = key if isinstance(key, tuple) else (key,)
        row: dict[str, Any] = dict(zip(keys, key))
        for q in quantities:
            x = g[q].to_numpy(dtype=float)
            x = x[np.isfinite(x)]
            n = int(x.size)
            mean = float(np.mean(x)) if n else math.nan
            std = float(np.std(x, ddof=1)) if n > 1 else math.nan
            half = t_quantile(n - 1) * std / math.sqrt(n) if n > 1 else math.nan
            row.update({q: mean, f"{q}_std": std, f"{q}_n": n, f"{q}_ci95_lo": mean - half, f"{q}_ci95_hi": mean + half})
        rows.append(row)
    return pd.DataFrame(rows)


def welch(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Difference ``mean(b) - mean(a)``, its 95 % CI, Welch's t and two-sided p-value."""
    from scipy import special

    a = a[np.isfinite(a)]
    b = b[np.isfinite(b)]
    na, nb = a.size, b.size
    d = float(np.mean(b) - np.mean(a)) if na and nb else math.nan
    out = {"difference": d, "ci95_lo": math.nan, "ci95_hi": math.nan, "t": math.nan, "df": math.nan, "p": math.nan}
    if na < 2 or nb < 2:
        return out
    va, vb = float(np.var(a, ddof=1)) / na, float(np.var(b, ddof=1)) / nb
    se2 = va + vb
    if not se2 > 0:
        return out
    se = math.sqrt(se2)
    df = se2 * se2 / (va * va / (na - 1) + vb * vb / (nb - 1)) if va * va / (na - 1) + vb * vb / (nb - 1) > 0 else float(na + nb - 2)
    t = d / se
    p = float(2.0 * special.stdtr(df, -abs(t)))  # = 2 scipy.stats.t.sf(|t|, df)
    half = t_quantile(df) * se
    out.update({"ci95_lo": d - half, "ci95_hi": d + half, "t": t, "df": df, "p": p})
    return out


def holm(p: Sequence[float]) -> np.ndarray:
    """Holm-corrected p-values (NaN stays NaN and does not count in the family)."""
    p = np.asarray(p, dtype=float)
    out = np.full(p.shape, math.nan)
    idx = np.flatnonzero(np.isfinite(p))
    m = idx.size
    if m == 0:
        return out
    order = idx[np.argsort(p[idx], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def compare(ours: pd.DataFrame, base: pd.DataFrame | None, keys: Sequence[str], quantities: Mapping[str, MinDifference]) -> pd.DataFrame:
    """One row per condition of ``ours`` (per-run rows, several per condition): for each
    quantity the means, the difference with its CI, Welch's p, the Holm-corrected p and the
    verdict; ``changed`` (any quantity) and ``tested``."""
    keys = list(keys)
    conds = ours.drop_duplicates(keys)[keys].reset_index(drop=True)
    rows = []
    for _, c in conds.iterrows():
        sel_o = np.logical_and.reduce([_eq(ours[k], c[k]) for k in keys]) if keys else np.ones(len(ours), bool)
        sel_b = (np.logical_and.reduce([_eq(base[k], c[k]) for k in keys]) if keys else np.ones(len(base), bool)) if base is not None and len(base) else None
        row = {k: c[k] for k in keys}
        for q in quantities:
            a = base[q].to_numpy(dtype=float)[sel_b] if sel_b is not None else np.array([])
            b = ours[q].to_numpy(dtype=float)[sel_o]
            w = welch(a, b)
            row.update({f"{q}": float(np.nanmean(b)) if b.size else math.nan,
                        f"baseline_{q}": float(np.nanmean(a)) if a.size else math.nan,
                        f"{q}_n": int(np.isfinite(b).sum()), f"baseline_{q}_n": int(np.isfinite(a).sum()),
                        f"{q}_difference": w["difference"], f"{q}_difference_ci95_lo": w["ci95_lo"],
                        f"{q}_difference_ci95_hi": w["ci95_hi"], f"{q}_p": w["p"]})
        rows.append(row)
    out = pd.DataFrame(rows)
    if out.empty:
        return out
    qs = list(quantities)
    p_all = np.concatenate([out[f"{q}_p"].to_numpy(dtype=float) for q in qs])
    p_adj = holm(p_all).reshape(len(qs), len(out))
    changed = np.zeros(len(out), bool)
    tested = np.zeros(len(out), bool)
    for i, q in enumerate(qs):
        out[f"{q}_p_holm"] = p_adj[i]
        md = quantities[q]
        sig = np.nan_to_num(p_adj[i], nan=1.0) < ALPHA
        big = np.array([md.exceeded(d, m) for d, m in zip(out[f"{q}_difference"], out[f"baseline_{q}"])])
        out[f"{q}_changed"] = sig & big
        changed |= sig & big
        tested |= np.isfinite(p_adj[i])
    out["changed"] = changed
    out["tested"] = tested
    return out


def _eq(col: pd.Series, v) -> np.ndarray:
    x = col.to_numpy()
    if isinstance(v, float) and math.isnan(v):
        return pd.isna(col).to_numpy()
    if isinstance(v, (float, np.floating)):
        return np.isclose(x.astype(float), float(v), rtol=1e-9, atol=1e-12)
    return x == v


def rule_text(quantities: Mapping[str, MinDifference]) -> str:
    """One line stating the verdict rule of a comparison."""
    th = "; ".join(f"{q}: {m.text()}" for q, m in quantities.items())
    return f"changed = Holm-corrected p < {ALPHA:g} ({TEST}) and the difference above the practically relevant one ({th})"
