"""Real leader-follower pairs for calibrating and replaying the stochastic driver model.

The CSV layout is the one of ``shared/data`` (see its README): one row per pair and sample,

``pair_id, t, v_leader, v_follower, gap`` (required), ``a_leader, a_follower`` and others optional.

Units are SI (s, m, m/s, m/s^2). :func:`load_pairs` is strict at the boundary: every problem a calibration or a
replay would silently absorb (a missing column, a NaN, time running backwards, speeds in km/h) is a
:class:`~sdhl_runtime.errors.ConfigError` that names the file, the column and the pair.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.signal import savgol_filter

from sdhl_runtime.errors import ConfigError

REQUIRED_COLUMNS = ("pair_id", "t", "v_leader", "v_follower", "gap")
OPTIONAL_COLUMNS = ("a_leader", "a_follower")
# 50 m/s = 180 km/h: no car-following record here comes near it, while any urban or freeway record given in
# km/h exceeds it. Speeds between 50/3.6 and 50 m/s in km/h are caught by the gap-rate check below.
MAX_SPEED = 50.0
# GNSS Doppler speed at standstill scatters a few cm/s around zero; such values are set to 0, larger negative
# speeds are an error (a car-following record has no reversing).
NEGATIVE_SPEED_TOLERANCE = 0.05
MIN_SAMPLES = 30
# d(gap)/dt must equal v_leader - v_follower. The least-squares slope of one on the other is about 1.0 on all
# 133 shared pairs (0.998-1.028); a record in km/h gives 1/3.6 = 0.28, a gap in feet 3.28.
GAP_RATE_SLOPE_RANGE = (0.6, 1.6)
GAP_RATE_MIN_EXCITATION = 0.3  # m/s, std of v_leader - v_follower below which the slope is not identifiable
DT_RELATIVE_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Pair:
    """One leader-follower record, validated: uniform time step, finite, SI units, gap >= 0, speeds >= 0.

    ``a_leader`` / ``a_follower`` are the file's columns when present, else ``numpy.gradient`` of the speed.
    """

    pair_id: int
    source: str
    t: np.ndarray
    v_leader: np.ndarray
    v_follower: np.ndarray
    gap: np.ndarray
    a_leader: np.ndarray
    a_follower: np.ndarray

    @property
    def dt(self) -> float:
        return float((self.t[-1] - self.t[0]) / (len(self.t) - 1))

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def follower_distance(self) -> np.ndarray:
        """Distance driven by the follower since t[0] (trapezoidal integral of its speed)."""
        return np.concatenate(([0.0], np.cumsum(0.5 * (self.v_follower[1:] + self.v_follower[:-1]) * self.dt)))

    def leader_rear_position(self) -> np.ndarray:
        """Leader's rear bumper in the follower's frame at t[0]: follower distance + gap.

        A simulated follower that drives ``x_sim`` metres then has the gap ``leader_rear_position() - x_sim``,
        which equals the recorded gap whenever it drove as far as the real one.
        """
        return self.follower_distance() + self.gap


def parse_pair_ids(text: str, field: str = "--pairs") -> list[int]:
    """``"2-4,6,46-165"`` -> ``[2, 3, 4, 6, 46, ..., 165]`` (order kept, duplicates dropped)."""
    ids: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo_s, sep, hi_s = part.partition("-")
        try:
            lo = int(lo_s)
            hi = int(hi_s) if sep else lo
        except ValueError:
            raise ConfigError(field, f"bad pair id {part!r}; expected integers or ranges like 2-4,46") from None
        if hi < lo:
            raise ConfigError(field, f"bad range {part!r}: end before start")
        ids.extend(i for i in range(lo, hi + 1) if i not in ids)
    if not ids:
        raise ConfigError(field, "no pair ids given")
    return ids


def _describe_ids(ids: Iterable[int]) -> str:
    """Compact ranges for messages: [1,2,3,5] -> '1-3, 5'."""
    out: list[str] = []
    run: list[int] = []
    for i in sorted(ids):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [i]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


def _parse_slowly(body: list[list[str]], j: int, field: str, name: str) -> np.ndarray:
    values = np.empty(len(body))
    for i, row in enumerate(body):
        cell = row[j].strip() if j < len(row) else ""
        try:
            values[i] = float(cell) if cell else math.nan
        except ValueError:
            raise ConfigError(f"{field}: column {name}", f"not a number {cell!r} in data row {i + 1}") from None
    return values


def _read_columns(path: Path) -> tuple[dict[str, np.ndarray], int]:
    field = f"--data {path}"
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise ConfigError("--data", f"file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("--data", f"cannot read {path}: {exc}") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise ConfigError(field, "empty file (no header, no rows)")
    header = [c.strip() for c in rows[0]]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ConfigError(f"{field}: column {missing[0]}",
                          f"missing; required columns: {', '.join(REQUIRED_COLUMNS)}; found: {', '.join(header)}")
    body = rows[1:]
    if not body:
        raise ConfigError(field, "empty file (header only, no rows)")
    wanted = [c for c in header if c in REQUIRED_COLUMNS or c in OPTIONAL_COLUMNS]
    cols: dict[str, np.ndarray] = {}
    for name in wanted:
        j = header.index(name)
        try:
            # Fast path; empty cells and bad numbers fall through to the row-by-row pass that names them.
            values = np.array([row[j] for row in body], dtype=float)
            if not all(len(row) > j and row[j].strip() for row in body):
                raise ValueError
        except (ValueError, IndexError):
            values = _parse_slowly(body, j, field, name)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            pid = cols["pair_id"][i] if "pair_id" in cols and name != "pair_id" else None
            where = f" (pair {pid:g})" if pid is not None and math.isfinite(pid) else ""
            raise ConfigError(f"{field}: column {name}",
                              f"NaN or missing value in data row {i + 1}{where}; {int(bad.sum())} such rows")
        cols[name] = values
    return cols, len(body)


def _check_pair(p: Pair, field: str) -> None:
    where = f"{field}: pair {p.pair_id}"
    if p.n < MIN_SAMPLES:
        raise ConfigError(where, f"only {p.n} samples; at least {MIN_SAMPLES} are needed")
    steps = np.diff(p.t)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0))
        raise ConfigError(f"{where}: column t",
                          f"time not increasing at t = {p.t[k]:g} -> {p.t[k + 1]:g} s (sample {k + 1})")
    dt = p.dt
    off = np.abs(steps - dt) > DT_RELATIVE_TOLERANCE * dt + 1e-6
    if off.any():
        k = int(np.argmax(off))
        raise ConfigError(f"{where}: column t",
                          f"non-uniform time step {steps[k]:g} s at t = {p.t[k]:g} s (mean step {dt:g} s); "
                          "split the record at gaps")
    for name in ("v_leader", "v_follower"):
        v = getattr(p, name)
        if v.max() > MAX_SPEED:
            raise ConfigError(f"{where}: column {name}",
                              f"speed {v.max():.1f} above {MAX_SPEED:g} m/s: units look like km/h; give m/s")
        if v.min() < -NEGATIVE_SPEED_TOLERANCE:
            raise ConfigError(f"{where}: column {name}", f"negative speed {v.min():g} m/s")
    if p.gap.min() < 0.0:
        raise ConfigError(f"{where}: column gap", f"negative gap {p.gap.min():g} m (bumper-to-bumper gap >= 0)")
    rel = p.v_leader - p.v_follower
    rel_mid = 0.5 * (rel[1:] + rel[:-1])
    if rel_mid.std() >= GAP_RATE_MIN_EXCITATION:
        rate = np.diff(p.gap) / dt
        rel_c = rel_mid - rel_mid.mean()
        slope = float(np.dot(rate - rate.mean(), rel_c) / np.dot(rel_c, rel_c))
        lo, hi = GAP_RATE_SLOPE_RANGE
        if not lo <= slope <= hi:
            hint = "speeds look like km/h" if slope < lo else "gap looks like feet or speeds are too small"
            raise ConfigError(f"{where}: column v_leader",
                              f"units inconsistent: d(gap)/dt = {slope:.2f} x (v_leader - v_follower), "
                              f"expected 1 ({hint})")


def load_pairs(paths: Sequence[str | Path], pair_ids: Sequence[int] | None = None) -> list[Pair]:
    """Read, split by ``pair_id`` and validate leader-follower pairs from one or more CSV files.

    Pairs keep the order of first appearance; ``pair_ids`` selects (and orders) a subset, an unknown id is an
    error. Speeds in ``[-0.05, 0)`` m/s (GNSS noise at standstill) are set to 0; every other problem raises
    :class:`ConfigError` naming file, pair and column.
    """
    if not paths:
        raise ConfigError("--data", "no CSV files given")
    pairs: dict[int, Pair] = {}
    for raw in paths:
        path = Path(raw)
        field = f"--data {path}"
        cols, _ = _read_columns(path)
        ids = cols["pair_id"]
        if (ids != np.round(ids)).any():
            i = int(np.argmax(ids != np.round(ids)))
            raise ConfigError(f"{field}: column pair_id", f"not an integer: {ids[i]:g} in data row {i + 1}")
        order = list(dict.fromkeys(ids.astype(int).tolist()))
        for pid in order:
            if pid in pairs:
                raise ConfigError(f"{field}: pair {pid}", f"pair id also in {pairs[pid].source}; ids must be unique")
            m = ids == pid
            if np.diff(np.flatnonzero(m)).max(initial=1) != 1:
                raise ConfigError(f"{field}: pair {pid}", "rows of the pair are not contiguous in the file")

            def col(name: str, m: np.ndarray = m, cols: dict[str, np.ndarray] = cols) -> np.ndarray:
                return cols[name][m].copy()

            t = col("t")
            v_l = np.where((col("v_leader") < 0) & (col("v_leader") >= -NEGATIVE_SPEED_TOLERANCE), 0.0,
                           col("v_leader"))
            v_f = np.where((col("v_follower") < 0) & (col("v_follower") >= -NEGATIVE_SPEED_TOLERANCE), 0.0,
                           col("v_follower"))
            dt = (t[-1] - t[0]) / max(len(t) - 1, 1) if len(t) > 1 else 1.0
            a_l = col("a_leader") if "a_leader" in cols else (np.gradient(v_l, dt) if len(t) > 1 else 0 * v_l)
            a_f = col("a_follower") if "a_follower" in cols else (np.gradient(v_f, dt) if len(t) > 1 else 0 * v_f)
            p = Pair(pid, str(path), t, v_l, v_f, col("gap"), a_l, a_f)
            _check_pair(p, field)
            pairs[pid] = p
    if pair_ids is not None:
        unknown = [i for i in pair_ids if i not in pairs]
        if unknown:
            raise ConfigError("--pairs", f"unknown pair id {unknown[0]}; the data hold {_describe_ids(pairs)}")
        selected = [pairs[i] for i in dict.fromkeys(pair_ids)]
    else:
        selected = list(pairs.values())
    dts = {round(p.dt, 6) for p in selected}
    if len(dts) > 1:
        first = selected[0]
        other = next(p for p in selected if abs(p.dt - first.dt) > DT_RELATIVE_TOLERANCE * first.dt)
        raise ConfigError(f"--data {other.source}: pair {other.pair_id}",
                          f"time step {other.dt:g} s differs from {first.dt:g} s of pair {first.pair_id}; "
                          "resample to one rate")
    return selected


def smoothed_speed(v: np.ndarray, dt: float, window_s: float) -> np.ndarray:
    """Savitzky-Golay (quadratic) smoothing of a speed record over a centred window of ``window_s`` seconds.

    ``window_s = 0`` returns the speed unchanged. The quadratic fit keeps the peaks of braking events that a
    moving average of the same width would flatten.
    """
    if window_s <= 0:
        return v
    n = int(round(window_s / dt)) | 1  # odd number of samples
    if n < 5 or n > len(v):
        return v
    return savgol_filter(v, n, 2, mode="interp")


@dataclass(frozen=True)
class OneStepSamples:
    """Observed transitions ``(v(k), gap(k)) -> a(k+1)`` pooled over pairs, for the likelihood.

    ``a_next[k] = (v~(k+1) - v~(k)) / dt`` with ``v~`` the smoothed follower speed: the acceleration applied over
    the step under the Euler transition ``v(k+1) = v(k) + dt * a(k+1)`` that the simulator integrates.
    Samples with ``v(k) < v_min`` are excluded (see :func:`one_step_samples`); ``pair_index`` maps each sample to
    its pair (0..P-1 in the order given).
    """

    v: np.ndarray
    gap: np.ndarray
    a_next: np.ndarray
    pair_index: np.ndarray
    n_pairs: int
    n_total: int  # before the low-speed exclusion


def one_step_samples(pairs: Sequence[Pair], smooth_s: float, v_min: float) -> OneStepSamples:
    """Transitions of every pair; near standstill (``v < v_min``) the model's variance ``sigma0^2 v dt``
    vanishes while real drivers still creep and start, so those samples carry no usable likelihood."""
    vs, gs, As, idx = [], [], [], []
    n_total = 0
    for j, p in enumerate(pairs):
        v_s = smoothed_speed(p.v_follower, p.dt, smooth_s)
        a_next = np.diff(v_s) / p.dt
        v, g = p.v_follower[:-1], p.gap[:-1]
        keep = v >= v_min
        n_total += len(v)
        vs.append(v[keep])
        gs.append(g[keep])
        As.append(a_next[keep])
        idx.append(np.full(int(keep.sum()), j))
    return OneStepSamples(np.concatenate(vs), np.concatenate(gs), np.concatenate(As),
                          np.concatenate(idx).astype(int), len(pairs), n_total)
