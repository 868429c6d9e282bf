"""Statistics of an evaluation campaign: per-cell means with 95 % confidence intervals, and the paired
SDHL-vs-baseline comparison.

The runs of one grid cell differ only in the seed of the human leader's noise, and both controllers see the
same seeds, so the comparison is paired: for seed ``i`` the difference ``d_i = sdhl_i - baseline_i`` removes the
part of the spread that the leader's draw causes in both. Intervals:

* means and mean differences: Student t (the runs are independent draws; with 20 or so seeds the t interval is
  adequate even for skewed MOEs such as a minimum gap);
* relative changes ``100 (mean sdhl - mean baseline) / mean baseline``, a ratio, and the grid-level headline (the
  mean over cells of the per-cell relative changes): percentile bootstrap that resamples seeds *in pairs*
  (the same resampled seeds for both controllers), within each cell for the headline (stratified).

The bootstrap generator is seeded, so the same runs always give the same report. Non-finite values (an ``O_t``
of a follower that never accelerated, say) are left out and counted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

CONFIDENCE = 0.95
BOOTSTRAP_REPLICATES = 4000
BOOTSTRAP_SEED = 20240607


def _t_quantile(df: int, confidence: float) -> float:
    from scipy import stats  # lazy: aggregation is the only user

    return float(stats.t.ppf(0.5 + confidence / 2.0, df))


def mean_ci(values: Sequence[float | None], confidence: float = CONFIDENCE) -> dict[str, Any]:
    """``{"n", "mean", "std", "ci95": [lo, hi], "n_nonfinite"}`` of the finite values (t interval).

    One value has a mean but no interval (``std`` and ``ci95`` are ``None``); no value has no mean either.
    """
    x = np.array([v for v in values if v is not None], dtype=float)
    finite = x[np.isfinite(x)]
    out: dict[str, Any] = {"n": int(finite.size), "n_nonfinite": int(len(values) - finite.size),
                           "mean": None, "std": None, "ci95": None}
    if finite.size == 0:
        return out
    mean = float(finite.mean())
    out["mean"] = mean
    if finite.size >= 2:
        std = float(finite.std(ddof=1))
        half = _t_quantile(finite.size - 1, confidence) * std / math.sqrt(finite.size)
        out["std"] = std
        out["ci95"] = [mean - half, mean + half]
    return out


def _paired_arrays(sdhl: Sequence[float | None], baseline: Sequence[float | None]) -> tuple[np.ndarray, np.ndarray]:
    """The seeds where both controllers have a finite value (pairs are kept together)."""
    if len(sdhl) != len(baseline):
        raise ValueError(f"paired samples need equal lengths, got {len(sdhl)} and {len(baseline)}")
    s = np.array([np.nan if v is None else v for v in sdhl], dtype=float)
    b = np.array([np.nan if v is None else v for v in baseline], dtype=float)
    keep = np.isfinite(s) & np.isfinite(b)
    return s[keep], b[keep]


def _relative_pct(s_mean: np.ndarray | float, b_mean: np.ndarray | float) -> np.ndarray | float:
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * (np.asarray(s_mean) - np.asarray(b_mean)) / np.abs(np.asarray(b_mean))


def paired_difference(
    sdhl: Sequence[float | None],
    baseline: Sequence[float | None],
    confidence: float = CONFIDENCE,
    replicates: int = BOOTSTRAP_REPLICATES,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, Any]:
    """SDHL minus baseline over paired seeds: mean difference (t interval) and relative change (bootstrap).

    ``sdhl[i]`` and ``baseline[i]`` must come from the same seed. ``rel_change_pct`` is relative to ``|mean
    baseline|``; it is ``None`` when the baseline mean is 0.
    """
    s, b = _paired_arrays(sdhl, baseline)
    diff = mean_ci((s - b).tolist(), confidence)
    out: dict[str, Any] = {"n_pairs": int(s.size), "mean_diff": diff["mean"], "ci95": diff["ci95"],
                           "rel_change_pct": None, "rel_ci95_pct": None}
    if s.size == 0 or b.mean() == 0.0:
        return out
    out["rel_change_pct"] = float(_relative_pct(s.mean(), b.mean()))
    if s.size >= 2:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, s.size, size=(replicates, s.size))
        rel = _relative_pct(s[idx].mean(axis=1), b[idx].mean(axis=1))
        rel = rel[np.isfinite(rel)]
        if rel.size:
            lo, hi = np.percentile(rel, [50.0 * (1 - confidence), 100.0 - 50.0 * (1 - confidence)])
            out["rel_ci95_pct"] = [float(lo), float(hi)]
    return out


def pooled_relative_change(
    cells: Sequence[tuple[Sequence[float | None], Sequence[float | None]]],
    confidence: float = CONFIDENCE,
    replicates: int = BOOTSTRAP_REPLICATES,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, Any]:
    """Mean over cells of the per-cell relative change (%), with a stratified paired bootstrap interval.

    ``cells`` holds one ``(sdhl, baseline)`` pair of per-seed samples per cell. Each replicate resamples the
    seeds of every cell independently (in pairs) and recomputes the mean of the per-cell relative changes.
    Cells whose baseline mean is 0 or that have no finite pair are left out (``n_cells`` says how many count).
    """
    rng = np.random.default_rng(seed)
    point: list[float] = []
    reps: list[np.ndarray] = []
    for sdhl, baseline in cells:
        s, b = _paired_arrays(sdhl, baseline)
        if s.size == 0 or b.mean() == 0.0:
            continue
        point.append(float(_relative_pct(s.mean(), b.mean())))
        idx = rng.integers(0, s.size, size=(replicates, s.size))
        reps.append(np.asarray(_relative_pct(s[idx].mean(axis=1), b[idx].mean(axis=1)), dtype=float))
    out: dict[str, Any] = {"n_cells": len(point), "mean_pct": None, "ci95_pct": None,
                           "per_cell_pct": point}
    if not point:
        return out
    out["mean_pct"] = float(np.mean(point))
    stacked = np.vstack(reps).mean(axis=0)
    stacked = stacked[np.isfinite(stacked)]
    if stacked.size:
        lo, hi = np.percentile(stacked, [50.0 * (1 - confidence), 100.0 - 50.0 * (1 - confidence)])
        out["ci95_pct"] = [float(lo), float(hi)]
    return out
