"""Measures of effectiveness (MOEs) of the paper, section 4, as small pure functions of sampled signals.

All signals are 1-D arrays sampled at a fixed step ``dt``. The paper's MOEs: follower acceleration range, FFT of
follower acceleration (average magnitude and frequency), perceived safety ``P_s`` from the time to collision,
minimum following distance, oscillation transfer ``O_t``. The others (collisions, time below a safety gap, RMS
jerk, a frequency-domain string-stability gain) are ours, for the closed-loop checks.

``scipy`` is imported only by :func:`string_stability_gain`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sdhl_runtime.errors import ConfigError

if TYPE_CHECKING:
    from .world import Trajectories

FloatArray = NDArray[np.float64]

# Perceived-safety logistic (DESIGN.md, "Known pitfalls": the printed eq. 30 has the sign of the TTC term flipped).
PS_C = 1.0
PS_B = -2.2
PS_W = 1.0  # 1/s
SAFETY_GAP = 5.0  # m, default threshold of time_below_gap


def _signal(name: str, x: ArrayLike, min_len: int = 1) -> FloatArray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 1:
        raise ConfigError(name, f"must be a 1-D signal, got shape {arr.shape}")
    if arr.size < min_len:
        raise ConfigError(name, f"needs at least {min_len} samples, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(name, f"has a non-finite sample at index {int(np.argmin(np.isfinite(arr)))}")
    return arr


def _dt(dt: float) -> float:
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ConfigError("dt", f"must be a finite step > 0, got {dt!r}")
    return float(dt)


def _same_length(**signals: FloatArray) -> None:
    sizes = {name: s.size for name, s in signals.items()}
    if len(set(sizes.values())) > 1:
        raise ConfigError(next(iter(sizes)), f"signals must have equal lengths, got {sizes}")


# -- acceleration oscillation --------------------------------------------------------------------------------


def accel_range(accel: ArrayLike) -> float:
    """Acceleration range ``max(a) - min(a)`` of one follower (paper MOE "acceleration range", Figs. 6-7)."""
    a = _signal("accel", accel)
    return float(a.max() - a.min())


def amplitude_spectrum(accel: ArrayLike, dt: float) -> tuple[FloatArray, FloatArray]:
    """One-sided amplitude spectrum of the mean-removed acceleration (paper MOE "FFT of acceleration").

    Returns ``(freq, amplitude)`` for the ``rfft`` bins ``f_j = j / (n dt)``. Scaled so that a sinusoid of
    amplitude ``A`` on a bin reads ``A`` there: ``|X_j| / n``, doubled except at DC and (even ``n``) Nyquist.
    """
    a = _signal("accel", accel, min_len=2)
    dt = _dt(dt)
    n = a.size
    amp = np.abs(np.fft.rfft(a - a.mean())) / n
    amp[1 : (n + 1) // 2] *= 2.0  # bins with a mirror image; DC and the even-n Nyquist bin have none
    return np.fft.rfftfreq(n, dt), amp


def fft_mean_magnitude(accel: ArrayLike, dt: float) -> float:
    """Average FFT magnitude of a follower's acceleration (paper MOE "oscillation magnitude").

    The mean of :func:`amplitude_spectrum` over the bins ``f > 0``. It scales with ``1 / n`` for a narrow-band
    signal, so compare runs of equal length only.
    """
    _, amp = amplitude_spectrum(accel, dt)
    return float(amp[1:].mean())


def fft_mean_frequency(accel: ArrayLike, dt: float) -> float:
    """Magnitude-weighted mean frequency ``sum(f |X|) / sum(|X|)`` over ``f > 0`` (paper MOE "oscillation frequency").

    NaN for a constant signal (no oscillation has no frequency).
    """
    freq, amp = amplitude_spectrum(accel, dt)
    total = float(amp[1:].sum())
    if total == 0.0:
        return math.nan
    return float((freq[1:] * amp[1:]).sum() / total)


def oscillation_transfer(accel_front: ArrayLike, accel_rear: ArrayLike) -> float:
    """``O_t`` = acceleration range of the rear follower / that of the front one (paper: follower 2 / follower 1).

    ``O_t < 1`` means the oscillation is damped along the platoon. Infinite if the front follower's acceleration is
    constant and the rear one's is not, NaN if both are constant.
    """
    front, rear = accel_range(accel_front), accel_range(accel_rear)
    if front == 0.0:
        return math.nan if rear == 0.0 else math.inf
    return rear / front


def oscillation_transfers(accels: Sequence[ArrayLike]) -> list[float]:
    """``O_t`` of each consecutive pair of followers ``(1, 2), (2, 3), ...``; the first is the paper's ``O_t``."""
    return [oscillation_transfer(accels[i], accels[i + 1]) for i in range(len(accels) - 1)]


def rms_jerk(accel: ArrayLike, dt: float) -> float:
    """Root-mean-square jerk, ``sqrt(mean((diff(a) / dt)^2))`` (comfort; not one of the paper's MOEs)."""
    a = _signal("accel", accel, min_len=2)
    jerk = np.diff(a) / _dt(dt)
    return float(np.sqrt(np.mean(jerk * jerk)))


def fallback_max_jerk(u: ArrayLike, shaped: ArrayLike, dt: float) -> float:
    """Largest command jerk ``|u[n] - u[n-1]| / dt`` over the steps ``n >= 1`` flagged in ``shaped``; 0.0 if none.

    ``u`` is the command the actuator received each step, ``shaped`` (booleans, as long as ``u``) flags the steps
    whose command came from a fallback law (ACC, STOP) or from the return to SDHL after one: the steps a node's
    jerk limit governs (:mod:`sdhl_runtime.fallback`), so that a run can be checked against that limit.
    """
    cmd = _signal("u", u)
    flags = np.asarray(shaped, dtype=bool)
    if flags.shape != cmd.shape:
        raise ConfigError("shaped", f"must have the shape of u {cmd.shape}, got {flags.shape}")
    dt = _dt(dt)
    sel = flags[1:]
    if not np.any(sel):
        return 0.0
    return float(np.max(np.abs(np.diff(cmd))[sel]) / dt)


# -- safety --------------------------------------------------------------------------------------------------


def time_to_collision(gap: ArrayLike, v_rear: ArrayLike, v_front: ArrayLike) -> FloatArray:
    """TTC = gap / (v_rear - v_front) while closing, ``inf`` otherwise, 0 at or past contact (paper eq. 30's input)."""
    g = _signal("gap", gap)
    vr = _signal("v_rear", v_rear)
    vf = _signal("v_front", v_front)
    _same_length(gap=g, v_rear=vr, v_front=vf)
    closing = vr - vf
    ttc = np.full(g.shape, np.inf)
    np.divide(g, closing, out=ttc, where=closing > 0.0)
    ttc[g <= 0.0] = 0.0
    return ttc


def perceived_safety(ttc: ArrayLike, c: float = PS_C, b: float = PS_B, w: float = PS_W) -> FloatArray:
    """Perceived safety ``P_s = c / (1 + exp(-b - w TTC))`` (paper eq. 30, sign as corrected in DESIGN.md).

    With the defaults: 0.5 at TTC = 2.2 s, rising with TTC, ``c`` = 1 when the gap is not closing (TTC = inf),
    about 0.10 at contact (TTC = 0).
    """
    t = np.asarray(ttc, dtype=float)
    if np.any(np.isnan(t)) or np.any(t < 0.0):
        raise ConfigError("ttc", "must be >= 0 (inf when not closing)")
    with np.errstate(over="ignore"):
        return np.asarray(c / (1.0 + np.exp(-b - w * t)), dtype=float)


def min_perceived_safety(gap: ArrayLike, v_rear: ArrayLike, v_front: ArrayLike) -> float:
    """Minimum over time of ``P_s`` of one follower (paper MOE "minimum P_s"; the paper reports it always > 0.5)."""
    return float(perceived_safety(time_to_collision(gap, v_rear, v_front)).min())


def mean_perceived_safety(gap: ArrayLike, v_rear: ArrayLike, v_front: ArrayLike) -> float:
    """Time-average of ``P_s`` of one follower (our reading of the paper's aggregate "perceived safety").

    The paper quotes perceived safety apart from the minimum ``P_s`` without defining the aggregate; the mean over
    the samples is the plain one. It is 1 for a run whose gap never closes.
    """
    return float(perceived_safety(time_to_collision(gap, v_rear, v_front)).mean())


def max_inverse_ttc(gap: ArrayLike, v_rear: ArrayLike, v_front: ArrayLike) -> float:
    """Peak closing rate relative to the gap, ``max(max(v_rear - v_front, 0) / gap)`` in 1/s (= ``max 1 / TTC``).

    A surrogate of actual (not perceived) collision risk that stays finite when the gap never closes (then 0),
    unlike the minimum TTC. ``inf`` at or past contact (gap <= 0).
    """
    ttc = time_to_collision(gap, v_rear, v_front)
    with np.errstate(divide="ignore"):
        return float(np.max(1.0 / ttc))


def min_gap(gap: ArrayLike) -> float:
    """Minimum following distance (bumper-to-bumper gap) over time (paper MOE "minimum following distance")."""
    return float(_signal("gap", gap).min())


def count_collisions(gap: ArrayLike) -> int:
    """Number of contacts: samples where the gap becomes <= 0 (from > 0, or at the first sample)."""
    touching = _signal("gap", gap) <= 0.0
    return int(touching[0]) + int(np.count_nonzero(touching[1:] & ~touching[:-1]))


def time_below_gap(gap: ArrayLike, dt: float, threshold: float = SAFETY_GAP) -> float:
    """Time spent with the gap below ``threshold`` m: ``dt`` times the number of samples with ``gap < threshold``."""
    g = _signal("gap", gap)
    if not math.isfinite(threshold):
        raise ConfigError("threshold", f"must be finite, got {threshold!r}")
    return float(np.count_nonzero(g < threshold)) * _dt(dt)


# -- string stability ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StringStabilityEstimate:
    """Empirical transfer ``|A_rear(f) / A_front(f)|`` on the frequencies where the front signal has energy."""

    peak_gain: float  # max over the retained frequencies; <= 1 is string stable (in this L2 sense)
    peak_frequency: float  # Hz, where the peak is
    freq: FloatArray  # retained frequencies
    gain: FloatArray  # |H1(f)| there
    coherence: FloatArray  # magnitude-squared coherence there (near 1: the estimate is trustworthy)


def string_stability_gain(
    accel_front: ArrayLike,
    accel_rear: ArrayLike,
    dt: float,
    nperseg: int | None = None,
    min_input_fraction: float = 0.01,
) -> StringStabilityEstimate:
    """Peak over frequency of ``|A_rear(f)| / |A_front(f)|`` between consecutive vehicles (string stability).

    Estimated robustly with Welch averaging (Hann windows, 50 % overlap, mean removed per segment) as the H1
    transfer estimate ``|P_fr(f)| / P_ff(f)``, where ``P_fr`` is the cross spectral density and ``P_ff`` the front
    signal's auto spectral density: noise in the rear signal that is uncorrelated with the front one averages out
    of ``P_fr`` instead of inflating the ratio as a ratio of raw FFTs would. Only frequencies ``f > 0`` with
    ``P_ff >= min_input_fraction * max P_ff`` are kept -- elsewhere the front signal carries too little energy for
    the ratio to mean anything. ``nperseg`` defaults to ``min(256, n)`` samples (25.6 s at 0.1 s); longer segments
    resolve lower frequencies, shorter ones average more.
    """
    from scipy import signal  # lazy: the world and the other metrics need only numpy

    front = _signal("accel_front", accel_front, min_len=8)
    rear = _signal("accel_rear", accel_rear, min_len=8)
    _same_length(accel_front=front, accel_rear=rear)
    dt = _dt(dt)
    if not 0.0 < min_input_fraction < 1.0:
        raise ConfigError("min_input_fraction", f"must be in (0, 1), got {min_input_fraction!r}")
    seg = min(256, front.size) if nperseg is None else int(nperseg)
    if not 8 <= seg <= front.size:
        raise ConfigError("nperseg", f"must be in [8, {front.size}], got {nperseg!r}")
    fs = 1.0 / dt
    freq, p_ff = signal.welch(front, fs=fs, nperseg=seg, detrend="constant")
    _, p_fr = signal.csd(front, rear, fs=fs, nperseg=seg, detrend="constant")
    _, p_rr = signal.welch(rear, fs=fs, nperseg=seg, detrend="constant")
    positive = freq > 0.0
    peak_input = float(p_ff[positive].max()) if np.any(positive) else 0.0
    if peak_input <= 0.0:
        raise ConfigError("accel_front", "has no oscillation: the transfer to the rear vehicle is undefined")
    keep = positive & (p_ff >= min_input_fraction * peak_input)
    gain = np.abs(p_fr[keep]) / p_ff[keep]
    with np.errstate(invalid="ignore", divide="ignore"):
        coherence = np.where(p_rr[keep] > 0.0, np.abs(p_fr[keep]) ** 2 / (p_ff[keep] * p_rr[keep]), 0.0)
    j = int(np.argmax(gain))
    return StringStabilityEstimate(
        peak_gain=float(gain[j]),
        peak_frequency=float(freq[keep][j]),
        freq=freq[keep],
        gain=gain,
        coherence=coherence,
    )


# -- one run -------------------------------------------------------------------------------------------------


def summarize(traj: Trajectories, t_start: float = 0.0, safety_gap: float = SAFETY_GAP) -> dict[str, Any]:
    """The per-follower MOEs of one run (the ``metrics.json`` fields the world can supply), from ``t >= t_start``.

    Lists have one entry per follower (1 .. N); ``oscillation_transfer`` has one per consecutive pair, its first
    entry being the paper's ``O_t``; ``collisions`` counts contacts of each follower with its predecessor.
    Controller-side fields (``deadline_misses``, ``compute_time_us``, ``rejected_frames``, ``mode_changes``) are
    not the world's to know.
    """
    dt = float(traj.t[1] - traj.t[0]) if traj.t.size > 1 else math.nan
    rows = traj.t >= t_start - 1e-9
    if np.count_nonzero(rows) < 2:
        raise ConfigError("t_start", f"leaves fewer than 2 samples (run ends at {traj.t[-1]} s)")
    accels: list[FloatArray] = []
    out: dict[str, list[Any]] = {
        "collisions": [],
        "min_gap": [],
        "accel_range": [],
        "min_ps": [],
        "fft_mean_magnitude": [],
        "fft_mean_frequency": [],
        "time_below_safety_gap": [],
        "rms_jerk": [],
    }
    for k in range(1, traj.n_followers + 1):
        i = traj.follower(k)
        a = traj.a[rows, i]
        g = traj.gap[rows, i]
        accels.append(a)
        out["collisions"].append(count_collisions(g))
        out["min_gap"].append(min_gap(g))
        out["accel_range"].append(accel_range(a))
        out["min_ps"].append(min_perceived_safety(g, traj.v[rows, i], traj.v[rows, i - 1]))
        out["fft_mean_magnitude"].append(fft_mean_magnitude(a, dt))
        out["fft_mean_frequency"].append(fft_mean_frequency(a, dt))
        out["time_below_safety_gap"].append(time_below_gap(g, dt, safety_gap))
        out["rms_jerk"].append(rms_jerk(a, dt))
    result: dict[str, Any] = dict(out)
    result["oscillation_transfer"] = oscillation_transfers(accels)
    result["safety_gap"] = safety_gap
    result["t_start"] = t_start
    return result


def min_ttc(gap: ArrayLike, v_rear: ArrayLike, v_front: ArrayLike) -> float:
    """Minimum time to collision (s) over the run: ``1 / max_inverse_ttc``; ``inf`` when the gap never closes,
    0 at or past contact."""
    inv = max_inverse_ttc(gap, v_rear, v_front)
    if inv <= 0.0:
        return math.inf
    return 0.0 if math.isinf(inv) else 1.0 / inv


# -- the leader model's online prediction quality (issue 11) ----------------------------------------------------

PREDICTION_HORIZON_S = 1.0
# A moment-matched spread below this (m/s for speed, m for gap: one step of the CAN signals' 0.01 resolution) is
# raised to it, so a tree that puts all its mass on one point gets a finite, very sharp NLL instead of a division
# by zero; such steps are counted as ``degenerate``.
PREDICTION_SD_FLOOR = 0.01
Z50 = 0.6744897501960817  # Phi^-1(0.75): central 50 % interval of a Gaussian is mu +- Z50 sd
Z90 = 1.6448536269514722  # Phi^-1(0.95)


def tree_prediction(tree: Mapping[str, Sequence[float]], steps: int, dt: float, v_background: float,
                    a_leader_now: float, hv_gap_var: float = 0.0,
                    hv_speeds: Sequence[float] | None = None) -> tuple[float, float, float, float, int]:
    """The leader's speed and radar gap ``steps * dt`` ahead as the scenario tree represents them:
    ``(mean_v, sd_v, mean_gap, sd_gap, deepest_depth)``.

    The distribution is a mixture of point masses over the tree's nodes. A node at depth ``steps`` carries its
    realisation probability; a shallower node carries its *residual* mass, its probability minus that of its
    children in the tree (the branches the best-first growth did not add, or pruned), extrapolated from its depth
    to ``steps`` with its leader acceleration held (the transition into it; the measured one at the root), the
    speed stopping at 0, and the background HV at its current speed ``v_background``, or, given ``hv_speeds``
    (its predicted speed at depths ``0..steps``, ``sdhl_runtime.driver_model.hv_speeds``), moving as predicted. The
    masses telescope to the root's probability 1, so every branch of the tree counts once. Nodes deeper than
    ``steps`` are not used. The mixture is summarised by its mean and standard deviation (moment matching);
    ``hv_gap_var``, the variance the HV's own motion adds to the gap (independent of the leader's branches, see
    :func:`sdhl_runtime.driver_model.hv_gap_variance`), is added to the gap's.
    """
    parent = np.asarray(tree["parent"], dtype=np.int64)
    depth = np.asarray(tree["depth"], dtype=np.int64)
    prob = np.asarray(tree["prob"], dtype=float)
    v = np.asarray(tree["v_leader"], dtype=float)
    gap = np.asarray(tree["radar_gap"], dtype=float)
    a = np.asarray(tree["a_leader"], dtype=float).copy()
    if parent.size == 0:
        raise ValueError("empty tree")
    a[parent < 0] = a_leader_now
    children = np.zeros_like(prob)
    inner = parent >= 0
    np.add.at(children, parent[inner], prob[inner])
    mass = np.where(depth == steps, prob, np.where(depth < steps, np.maximum(prob - children, 0.0), 0.0))
    total = mass.sum()
    if not total > 0.0:
        raise ValueError("tree carries no probability mass")
    w = mass / total
    tau = np.maximum(steps - depth, 0) * dt
    # held acceleration, stopping at 0 speed: travelled distance v tau + a tau^2 / 2 until the stop, then v^2/(2|a|)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_stop = np.where(a < 0.0, v / -a, np.inf)
    t_run = np.minimum(tau, t_stop)
    v_end = np.maximum(v + a * t_run, 0.0)
    travelled = v * t_run + 0.5 * a * t_run * t_run
    # the HV's distance from each depth to ``steps``: at its speed, plus what its predicted speeds add
    extra = np.zeros(steps + 1)
    if hv_speeds is not None:
        hv = np.asarray(hv_speeds, dtype=float)[:steps + 1]
        extra[:steps] = np.cumsum((dt * (hv[:steps] - v_background))[::-1])[::-1]
    gap_end = gap + (v_background * tau + extra[np.minimum(depth, steps)]) - travelled
    mv = float(w @ v_end)
    mg = float(w @ gap_end)
    sv = math.sqrt(max(float(w @ (v_end - mv) ** 2), 0.0))
    sg = math.sqrt(max(float(w @ (gap_end - mg) ** 2), 0.0) + hv_gap_var)
    return mv, sv, mg, sg, int(depth.max())


def gaussian_terms(mean: ArrayLike, sd: ArrayLike, truth: ArrayLike,
                   floor: float = PREDICTION_SD_FLOOR) -> tuple[np.ndarray, np.ndarray]:
    """Per prediction: the NLL (nats) of ``truth`` under N(mean, max(sd, floor)^2) and the standardised error
    ``|truth - mean| / max(sd, floor)``."""
    s = np.maximum(np.asarray(sd, dtype=float), floor)
    z = np.abs(np.asarray(truth, dtype=float) - np.asarray(mean, dtype=float)) / s
    return 0.5 * np.log(2.0 * math.pi * s * s) + 0.5 * z * z, z


def binned_scores(t: ArrayLike, nll: ArrayLike, z: ArrayLike, bin_s: float) -> dict[str, list[float]]:
    """Sums per bin of ``bin_s`` seconds of ``t`` (from 0): ``n``, ``nll`` (sum), ``in50`` and ``in90`` (counts
    inside the central intervals), so that bins add up exactly over runs."""
    tt = np.asarray(t, dtype=float)
    if tt.size == 0:
        return {"n": [], "nll": [], "in50": [], "in90": []}
    idx = np.floor(tt / bin_s + 1e-9).astype(int)
    nb = int(idx.max()) + 1
    zz = np.asarray(z, dtype=float)
    return {"n": np.bincount(idx, minlength=nb).astype(float).tolist(),
            "nll": np.bincount(idx, weights=np.asarray(nll, dtype=float), minlength=nb).tolist(),
            "in50": np.bincount(idx, weights=(zz <= Z50).astype(float), minlength=nb).tolist(),
            "in90": np.bincount(idx, weights=(zz <= Z90).astype(float), minlength=nb).tolist()}


def gaussian_scores(mean: ArrayLike, sd: ArrayLike, truth: ArrayLike,
                    floor: float = PREDICTION_SD_FLOOR) -> dict[str, Any]:
    """Mean NLL (nats) of ``truth`` under N(mean, max(sd, floor)^2), the fraction inside the central 50 % and 90 %
    intervals, the RMSE of the mean and how many predictions had ``sd < floor`` (``degenerate``)."""
    mu = np.asarray(mean, dtype=float)
    y = np.asarray(truth, dtype=float)
    s_raw = np.asarray(sd, dtype=float)
    if mu.size == 0:
        return {"n": 0, "nll": None, "nll_median": None, "coverage50": None, "coverage90": None, "rmse": None,
                "degenerate": 0}
    nll, z = gaussian_terms(mu, s_raw, y, floor)
    return {"n": int(mu.size), "nll": float(nll.mean()), "nll_median": float(np.median(nll)),
            "coverage50": float(np.mean(z <= Z50)), "coverage90": float(np.mean(z <= Z90)),
            "rmse": float(np.sqrt(np.mean((y - mu) ** 2))), "degenerate": int(np.count_nonzero(s_raw < floor))}
