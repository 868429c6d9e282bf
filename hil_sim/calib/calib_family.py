"""The family of leader models fitted and compared on their multi-step predictive distribution (issue 11).

Every model is what the controller's tree represents: from the measured state of the leader (speed ``v``,
radar gap ``s``, acceleration ``a``) and the speed ``v_HV`` and causal acceleration ``a_HV`` of the vehicle
ahead, the leader's next acceleration is ``N(mean, sigma0^2 v dt)`` with the mean of
:func:`sdhl_runtime.driver_model.branch_moments` (clipped to ``[a_min, a_max]``, where the tree's branch values
lie), and along the horizon

``a' = mean(v, s, a, v_HV - v) + sigma0 sqrt(v dt) eps``,  ``s' = s + dt (v_HV - v)``,  ``v' = max(v + dt a', 0)``,
``v_HV' = max(v_HV + dt a_HV, 0)``,  ``a_HV' = exp(-dt / tau_hv) a_HV``

(the order of :func:`codegen.reference.build_tree`: the gap moves with the parent's speeds; the HV's forecast is
:func:`sdhl_runtime.driver_model.hv_speeds`). The HV's own motion around that forecast, a random walk of its speed
of intensity ``sigma_hv`` that the tree does not branch on, adds ``sigma_hv^2 hv_gap_variance(k)`` to the gap's
variance, independent of the leader. Both HV parameters belong to every model, the floor too. The
predictive distribution of ``(v_k, s_k)``, ``k = 1..K``, is propagated by moments: the mean by the deterministic
recursion, the covariance of ``(v, s, a)`` by the Jacobian of that recursion plus the one-step noise (an extended Kalman
prediction without updates). The tree itself is a discrete (Gauss-Hermite) approximation of the same
Gaussian recursion; tests compare these moments with a Monte Carlo simulation of the model.

``const_accel`` is the floor: the leader holds its measured acceleration (``mean a' = a``), the noise a random
walk of the acceleration with the same ``sigma sqrt(v dt)`` scaling, ``sigma`` fitted like the others.

Fit: the mean over starts and horizons ``k = 1..K`` of the Gaussian negative log-likelihood of the recorded
``(v_k, s_k)`` (bivariate, with a small measurement-noise floor on the predictive variances), minimised by
L-BFGS-B in unit-box coordinates with batched forward-difference gradients. Validation: K-fold cross-validation
over pairs (every pair scored once by the fit on the other folds).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.optimize import minimize
from scipy.signal import savgol_coeffs
from scipy.stats import norm

from sdhl_runtime.config import MODELS, SPREADS, DriverModel
from sdhl_runtime.driver_model import HV_ACCEL_WINDOW_S, hv_gap_variance, spread_variance
from sdhl_runtime.errors import ConfigError

from ..jobs import progress_bar
from .calib_data import Pair

FLOOR = "const_accel"
FAMILY = MODELS + (FLOOR,)
HORIZON = 10  # steps: the tree's N
LEADER_ACCEL = ("causal", "broadcast")  # FamilySettings.leader_accel
A_MIN, A_MAX = -5.0, 3.0  # the controller's input bounds (config.vehicle), where the tree's branches lie
# Search box of every parameter (unit-box coordinates for the optimiser). Log-scaled ones are marked.
BOUNDS: dict[str, tuple[float, float]] = {
    "v0": (5.0, 60.0), "beta": (0.005, 8.0), "s_c": (0.5, 60.0), "alpha": (0.0, 8.0),
    "lam": (0.0, 5.0), "tau_r": (0.1, 20.0), "sigma0": (0.01, 10.0), "sigma_hv": (0.005, 5.0),
    "tau_hv": (0.05, 30.0),
}
LOG_SCALED = {"beta", "tau_r", "sigma0", "sigma_hv", "tau_hv"}
# the HV's motion (sigma_hv, tau_hv) belongs to every model, the floor too: it is the same forecast of the car ahead
HV = ("sigma_hv", "tau_hv")
PARAMS: dict[str, tuple[str, ...]] = {
    "paper": ("v0", "beta", "s_c", "alpha", "sigma0", *HV),
    "fvdm": ("v0", "beta", "s_c", "alpha", "lam", "sigma0", *HV),
    "ou_fvdm": ("v0", "beta", "s_c", "alpha", "lam", "tau_r", "sigma0", *HV),
    FLOOR: ("sigma0", *HV),
}
START: dict[str, float] = {"v0": 19.65, "beta": 0.5, "s_c": 5.38, "alpha": 2.66, "lam": 0.5, "tau_r": 1.0,
                           "sigma0": 0.5, "sigma_hv": 0.005, "tau_hv": 2.0}
# Where L-BFGS-B starts, per model (the best of the starts is kept). ou_fvdm also starts at a slow relaxation
# (tau_r = 2 s, a weak OVM term): from the generic start alone it stops in a worse local optimum with tau_r at
# its upper bound (docs/calibration.md).
STARTS: dict[str, list[dict[str, float]]] = {
    "paper": [START], "fvdm": [START], FLOOR: [START],
    "ou_fvdm": [START, {**START, "beta": 0.05, "lam": 0.5, "tau_r": 2.0, "sigma0": 0.2}],
}
Z50, Z90 = float(norm.ppf(0.75)), float(norm.ppf(0.95))
REPORT_STEPS = (5, 10)  # 0.5 s and 1 s ahead


@dataclass(frozen=True)
class FamilySettings:
    models: tuple[str, ...] = FAMILY
    folds: int = 5
    seed: int = 0
    horizon: int = HORIZON
    stride: int = 10  # samples between prediction starts (1 s; `--model all` takes ~4 min on 2 idle cores)
    v_min: float = 1.0  # m/s: starts below are left out (the model's spread vanishes at standstill)
    accel_window_s: float = 0.5  # causal estimate of the measured acceleration at a start
    # the leader's acceleration at a start: "causal", the least-squares slope of the last accel_window_s of speed
    # (what a controller could estimate from speeds alone), or "broadcast", the file's acceleration column, i.e.
    # what the leader sends over V2V and the node feeds the tree (in ../shared/data the speed's central difference;
    # the human grid broadcasts the same column). "broadcast" predicts better offline but fits a smaller sigma0 and
    # a longer tau_r, and the controller built on it is rougher on the human grid (docs/calibration.md)
    leader_accel: str = "causal"
    # Measurement-noise floors of the predictive distribution of the *recorded* values; without them the one-step
    # gap (deterministic in the model) and artefacts of the records dominate the likelihood (docs/calibration.md:
    # 0.02/0.02 without the HV's motion gave degenerate fits). The recorded gap's one-step residual is 3-4 mm (the
    # records are smoothed); 0.01 m is one step of the CAN resolution. With the HV's forecast (tau_hv) the 0.5 s
    # gap error is 0.025 m RMS, and the earlier 0.03 m alone over-covered it (docs/calibration.md)
    obs_sd_v: float = 0.05  # m/s
    obs_sd_s: float = 0.01  # m
    maxiter: int = 60
    # the speed dependence of the leader's spread (config.SPREADS): the paper's sqrt(v), or flat (ramped below
    # 1 m/s); the same for every member of the family, the floor too
    spread: str = "sqrt_v"
    progress: bool = True

    def __post_init__(self) -> None:
        for m in self.models:
            if m not in FAMILY:
                raise ConfigError("--model", f"must be one of {', '.join(FAMILY[:-1])} or all, got {m!r}")
        if self.folds < 2:
            raise ConfigError("--folds", f"must be >= 2 for the model family, got {self.folds}")
        if not 1 <= self.horizon <= 50:
            raise ConfigError("--horizon", f"must be in 1..50 steps, got {self.horizon}")
        if self.stride < 1:
            raise ConfigError("--stride", f"must be >= 1, got {self.stride}")
        if not (math.isfinite(self.v_min) and self.v_min > 0):
            raise ConfigError("--v-min", f"must be > 0 m/s, got {self.v_min}")
        if self.leader_accel not in LEADER_ACCEL:
            raise ConfigError("--leader-accel", f"must be one of {', '.join(LEADER_ACCEL)}, got {self.leader_accel!r}")
        if not (math.isfinite(self.accel_window_s) and self.accel_window_s > 0):
            raise ConfigError("--accel-window", f"must be > 0 s, got {self.accel_window_s}")
        if self.maxiter < 1:
            raise ConfigError("--maxiter", f"must be >= 1, got {self.maxiter}")
        if self.spread not in SPREADS:
            raise ConfigError("--spread", f"must be one of {', '.join(SPREADS)}, got {self.spread!r}")


# --- data: prediction starts and their k-step-ahead targets ----------------------------------------------


def causal_acceleration(v: np.ndarray, dt: float, window_s: float) -> np.ndarray:
    """The leader's acceleration as a controller could know it at sample i: the slope of a least-squares line
    through the last ``window_s`` seconds of speed (no future samples). The first samples are NaN."""
    n = max(int(round(window_s / dt)) + 1, 2)
    out = np.full(v.shape, np.nan)
    if len(v) < n:
        return out
    c = savgol_coeffs(n, 1, deriv=1, delta=dt, pos=n - 1, use="dot")
    out[n - 1:] = sliding_window_view(v, n) @ c
    return out


@dataclass(frozen=True)
class Starts:
    """Prediction starts ``(v, s, a, v_HV, a_HV)`` and the recorded ``v``, ``s`` 1..K steps later (``V[k-1]``)."""

    v: np.ndarray
    s: np.ndarray
    a: np.ndarray
    v_hv: np.ndarray
    a_hv: np.ndarray  # the HV's causal acceleration (the step's IN_A_HV, estimated the node's way)
    V: np.ndarray  # (K, N)
    S: np.ndarray  # (K, N)
    pair_index: np.ndarray
    n_total: int  # starts before the low-speed exclusion

    @property
    def n(self) -> int:
        return int(self.v.size)

    def subset(self, mask: np.ndarray) -> "Starts":
        return Starts(self.v[mask], self.s[mask], self.a[mask], self.v_hv[mask], self.a_hv[mask], self.V[:, mask],
                      self.S[:, mask], self.pair_index[mask], int(mask.sum()))


def prediction_starts(pairs: Sequence[Pair], horizon: int, stride: int, v_min: float,
                      accel_window_s: float, leader_accel: str = "causal") -> Starts:
    """Starts every ``stride`` samples of every pair (the platoon leader is the pair's recorded *follower*, the
    vehicle ahead the recorded leader) with ``v >= v_min`` and a full horizon of recorded future. The leader's
    acceleration is its recorded (broadcast) one or the causal slope of its speed (``leader_accel``); the starts are
    the same either way (the first ``accel_window_s`` of a pair has no causal estimate, nor the HV's)."""
    parts: list[tuple[np.ndarray, ...]] = []
    n_total = 0
    for j, p in enumerate(pairs):
        a = causal_acceleration(p.v_follower, p.dt, accel_window_s)
        if leader_accel == "broadcast":
            a = np.where(np.isfinite(a), p.a_follower, np.nan)
        # the HV's speed is the leader's plus its range rate in the node, the recorded front car's here
        a_hv = causal_acceleration(p.v_leader, p.dt, HV_ACCEL_WINDOW_S)
        known = np.isfinite(a) & np.isfinite(a_hv)
        first = int(np.argmax(known)) if known.any() else p.n
        idx = np.arange(first, p.n - horizon, stride)
        n_total += idx.size
        idx = idx[p.v_follower[idx] >= v_min]
        fut = idx[None, :] + np.arange(1, horizon + 1)[:, None]
        parts.append((p.v_follower[idx], p.gap[idx], a[idx], p.v_leader[idx], a_hv[idx], p.v_follower[fut],
                      p.gap[fut], np.full(idx.size, j)))
    cat = [np.concatenate([q[i] for q in parts], axis=-1) for i in range(8)]
    return Starts(*cat[:7], cat[7].astype(int), n_total)


# --- the predictive moments ---------------------------------------------------------------------------------


@dataclass
class Moments:
    """Predictive means and covariances of (v_k, s_k), k = 1..K, each (K, M, N) for M parameter sets."""

    mv: np.ndarray
    ms: np.ndarray
    pvv: np.ndarray
    pss: np.ndarray
    pvs: np.ndarray


def _col(values: dict[str, np.ndarray], name: str, default: float) -> np.ndarray:
    return values[name][:, None] if name in values else np.full((1, 1), default)


def predict(kind: str, values: dict[str, np.ndarray], st: Starts, horizon: int, dt: float,
            spread: str = "sqrt_v") -> Moments:
    """Moment propagation of the model ``kind`` for parameter sets ``values`` (each name -> (M,) array) from
    every start of ``st``; see the module docstring (``spread`` "flat": the one-step variance ``sigma0^2 dt``
    instead of ``sigma0^2 v dt``, :func:`sdhl_runtime.driver_model.spread_variance`)."""
    sig2 = _col(values, "sigma0", 0.3) ** 2
    hv2 = _col(values, "sigma_hv", 0.0) ** 2
    m = sig2.shape[0]
    n = st.n
    shape = (max(m, max((v.shape[0] for v in values.values()), default=1)), n)
    v = np.broadcast_to(st.v[None, :], shape).copy()
    s = np.broadcast_to(st.s[None, :], shape).copy()
    a = np.broadcast_to(st.a[None, :], shape).copy()
    # the HV's predicted speed: its measured acceleration decaying by exp(-dt / tau_hv) per step, stopping at 0
    # (sdhl_runtime.driver_model.hv_speeds); without tau_hv it keeps its speed
    v_hv = np.broadcast_to(st.v_hv[None, :], shape).copy()
    tau_hv = values.get("tau_hv")
    a_hv = st.a_hv[None, :] if tau_hv is not None else np.zeros((1, 1))
    rho_hv = np.exp(-dt / tau_hv)[:, None] if tau_hv is not None else 1.0
    z = np.zeros(shape)
    pvv, pss, paa, pvs, pva, psa = z.copy(), z.copy(), z.copy(), z.copy(), z.copy(), z.copy()
    if kind != FLOOR:
        v0, beta, s_c, alpha = (_col(values, k, START[k]) for k in ("v0", "beta", "s_c", "alpha"))
        lam = _col(values, "lam", 0.0) if kind != "paper" else np.zeros((1, 1))
        tau = _col(values, "tau_r", 1.0)
        offset = np.tanh(alpha)
    out = [np.empty((horizon,) + shape) for _ in range(5)]
    for k in range(horizon):
        if kind == FLOOR:
            mean = a
            mv_, ms_, ma_ = 0.0, 0.0, 1.0
        else:
            th = np.tanh(s / s_c - alpha)
            target = beta * (v0 / 2.0 * (th + offset) - v) + lam * (v_hv - v)
            inside = (target > A_MIN) & (target < A_MAX)
            target = np.clip(target, A_MIN, A_MAX)
            dtv = np.where(inside, -beta - lam, 0.0)
            dts = np.where(inside, beta * v0 / (2.0 * s_c) * (1.0 - th * th), 0.0)
            if kind == "ou_fvdm":
                g = dt / tau
                mean = a + g * (target - a)
                mv_, ms_, ma_ = g * dtv, g * dts, 1.0 - g
            else:
                mean = target
                mv_, ms_, ma_ = dtv, dts, 0.0
        q = sig2 * dt * spread_variance(spread, v)
        # F rows (state order v, s, a): v' = v + dt a', s' = s + dt (v_HV - v), a' = mean(v, s, a) + noise
        f_av, f_as, f_aa = mv_, ms_, ma_
        f_vv, f_vs, f_va = 1.0 + dt * f_av, dt * f_as, dt * f_aa
        # P' = F P F^T + q g g^T, g = (dt, 0, 1); rows of F P first
        r_v = (f_vv * pvv + f_vs * pvs + f_va * pva, f_vv * pvs + f_vs * pss + f_va * psa,
               f_vv * pva + f_vs * psa + f_va * paa)
        r_s = (pvv * -dt + pvs, pvs * -dt + pss, pva * -dt + psa)
        r_a = (f_av * pvv + f_as * pvs + f_aa * pva, f_av * pvs + f_as * pss + f_aa * psa,
               f_av * pva + f_as * psa + f_aa * paa)
        n_vv = r_v[0] * f_vv + r_v[1] * f_vs + r_v[2] * f_va + q * dt * dt
        n_vs = r_v[0] * -dt + r_v[1]
        n_va = r_v[0] * f_av + r_v[1] * f_as + r_v[2] * f_aa + q * dt
        n_ss = r_s[0] * -dt + r_s[1]
        n_sa = r_s[0] * f_av + r_s[1] * f_as + r_s[2] * f_aa
        n_aa = r_a[0] * f_av + r_a[1] * f_as + r_a[2] * f_aa + q
        pvv, pvs, pva, pss, psa, paa = n_vv, n_vs, n_va, n_ss, n_sa, n_aa
        s = s + dt * (v_hv - v)
        v = np.maximum(v + dt * mean, 0.0)
        v_hv = np.maximum(v_hv + dt * a_hv, 0.0)
        a_hv = a_hv * rho_hv
        a = mean
        for arr, val in zip(out, (v, s, pvv, pss + hv2 * hv_gap_variance(k + 1, dt), pvs)):
            arr[k] = val
    return Moments(*out)


# --- scores -----------------------------------------------------------------------------------------------


def nll_terms(mo: Moments, st: Starts, obs_sd_v: float, obs_sd_s: float) -> dict[str, np.ndarray]:
    """Per-horizon, per-start negative log-likelihoods (K, M, N): speed, gap and joint (bivariate)."""
    vv = mo.pvv + obs_sd_v**2
    ss = mo.pss + obs_sd_s**2
    ev = st.V[:, None, :] - mo.mv
    es = st.S[:, None, :] - mo.ms
    det = np.maximum(vv * ss - mo.pvs**2, 1e-300)
    quad = (ss * ev * ev - 2.0 * mo.pvs * ev * es + vv * es * es) / det
    c = math.log(2.0 * math.pi)
    return {"joint": 0.5 * (2.0 * c + np.log(det) + quad),
            "speed": 0.5 * (c + np.log(vv) + ev * ev / vv),
            "gap": 0.5 * (c + np.log(ss) + es * es / ss)}


def scores(mo: Moments, st: Starts, obs_sd_v: float, obs_sd_s: float, m: int = 0) -> dict[str, Any]:
    """k-step RMSE of speed and gap, NLL, and 50/90 % coverage of each, per horizon (lists over k = 1..K) and at
    the report horizons, for parameter set ``m``."""
    nll = nll_terms(mo, st, obs_sd_v, obs_sd_s)
    ev = st.V - mo.mv[:, m]
    es = st.S - mo.ms[:, m]
    zv = np.abs(ev) / np.sqrt(mo.pvv[:, m] + obs_sd_v**2)
    zs = np.abs(es) / np.sqrt(mo.pss[:, m] + obs_sd_s**2)
    per_k = {
        "rmse_speed": np.sqrt(np.mean(ev * ev, axis=1)), "rmse_gap": np.sqrt(np.mean(es * es, axis=1)),
        "nll_joint": nll["joint"][:, m].mean(axis=1), "nll_speed": nll["speed"][:, m].mean(axis=1),
        "nll_gap": nll["gap"][:, m].mean(axis=1),
        "cov50_speed": np.mean(zv <= Z50, axis=1), "cov90_speed": np.mean(zv <= Z90, axis=1),
        "cov50_gap": np.mean(zs <= Z50, axis=1), "cov90_gap": np.mean(zs <= Z90, axis=1),
    }
    return {"starts": st.n, "per_k": {k: [float(x) for x in v] for k, v in per_k.items()},
            "objective": float(nll["joint"][:, m].mean())}


def at_step(sc: dict[str, Any], key: str, k: int) -> float:
    return float(sc["per_k"][key][k - 1])


# --- fitting ----------------------------------------------------------------------------------------------


class Space:
    """Unit box <-> parameter values of one model (log scale for the scale parameters)."""

    def __init__(self, kind: str) -> None:
        self.names = PARAMS[kind]
        self.lo = np.array([self._t(n, BOUNDS[n][0]) for n in self.names])
        self.hi = np.array([self._t(n, BOUNDS[n][1]) for n in self.names])

    @staticmethod
    def _t(name: str, x: float) -> float:
        return math.log(x) if name in LOG_SCALED else x

    def values(self, z: np.ndarray) -> dict[str, np.ndarray]:
        z = np.atleast_2d(z)
        u = self.lo + z * (self.hi - self.lo)
        return {n: (np.exp(u[:, i]) if n in LOG_SCALED else u[:, i]) for i, n in enumerate(self.names)}

    def z(self, values: dict[str, float]) -> np.ndarray:
        """Unit-box coordinates of ``values``; a value outside its box is taken at the box's edge (sigma_hv = 0,
        no HV motion, at its lower bound)."""
        u = np.array([self._t(n, min(max(values[n], BOUNDS[n][0]), BOUNDS[n][1])) for n in self.names])
        return np.clip((u - self.lo) / (self.hi - self.lo), 0.0, 1.0)


def objective_values(kind: str, space: Space, z: np.ndarray, st: Starts, settings: FamilySettings,
                     dt: float) -> np.ndarray:
    mo = predict(kind, space.values(z), st, settings.horizon, dt, settings.spread)
    nll = nll_terms(mo, st, settings.obs_sd_v, settings.obs_sd_s)["joint"]
    return nll.mean(axis=(0, 2))


def fit_model(kind: str, st: Starts, settings: FamilySettings, dt: float, bar: Any = None,
              start: dict[str, float] | None = None) -> dict[str, Any]:
    """Minimise the mean multi-step joint NLL over the starts ``st``; returns the parameter values and info."""
    space = Space(kind)
    h = 1e-5
    p = len(space.names)

    def fg(z: np.ndarray) -> tuple[float, np.ndarray]:
        zz = np.vstack([z[None, :], np.minimum(z + h * np.eye(p), 1.0)])
        f = objective_values(kind, space, zz, st, settings, dt)
        step = np.diag(zz[1:]) - z
        step = np.where(step > 0, step, 1.0)
        g = (f[1:] - f[0]) / step
        g = np.where(np.diag(zz[1:]) > z, g, 0.0)  # at the upper edge: no forward step, gradient 0
        return float(f[0]), g

    t0 = time.perf_counter()
    res, total_nit = None, 0
    for s0 in [start] if start is not None else STARTS[kind]:
        r = minimize(fg, space.z(s0), jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * p,
                     options={"maxiter": settings.maxiter}, callback=(lambda *_: bar.update(1)) if bar else None)
        total_nit += int(r.nit)
        if res is None or r.fun < res.fun:
            res = r
    assert res is not None
    vals = {n: float(x[0]) for n, x in space.values(res.x).items()}
    z = np.clip(res.x, 0.0, 1.0)
    return {"params": vals, "objective": float(res.fun), "iterations": total_nit, "converged": bool(res.success),
            "at_bound": [n for n, zi in zip(space.names, z) if min(zi, 1.0 - zi) < 1e-3],
            "seconds": round(time.perf_counter() - t0, 1)}


def driver_of(kind: str, params: dict[str, float], base: DriverModel | None = None) -> DriverModel:
    """The DriverModel of a fitted family member (``const_accel`` has none)."""
    base = base or DriverModel()
    keep = {k: v for k, v in params.items() if k in PARAMS[kind]}
    return dataclasses.replace(base, **keep, model=kind)


# --- cross-validated comparison of the family --------------------------------------------------------------


def _assign_folds(pairs: Sequence[Pair], folds: int, seed: int) -> np.ndarray:
    from .calibration import assign_folds

    return assign_folds(pairs, folds, seed)


@dataclass
class FamilyResult:
    settings: FamilySettings
    fits: dict[str, dict[str, Any]]  # per model: the fit on all pairs
    cv: dict[str, dict[str, Any]]  # per model: pooled held-out scores, "by_source": {...}, "per_fold"
    pairs: list[Pair]
    starts: Starts
    runtime_s: float
    held_out: dict[str, list[dict[str, float]]] = field(default_factory=dict)  # per model, per fold params

    def to_json(self) -> dict[str, Any]:
        return {"models": list(self.settings.models), "fits": self.fits, "cross_validation": self.cv,
                "settings": {k: getattr(self.settings, k) for k in ("folds", "seed", "horizon", "stride", "v_min",
                                                                     "accel_window_s", "leader_accel", "obs_sd_v",
                                                                     "obs_sd_s", "maxiter", "spread")},
                "starts": {"used": self.starts.n, "total": self.starts.n_total},
                "runtime_s": round(self.runtime_s, 1)}


def _label(source: str) -> str:
    return Path(source).stem.removeprefix("openacc_").split("_")[0]


def compare_family(pairs: Sequence[Pair], settings: FamilySettings) -> FamilyResult:
    """Fit each model of ``settings.models`` on all pairs and score it by K-fold cross-validation over pairs
    (stratified by file): every start is predicted by the fit that did not see its pair."""
    t0 = time.perf_counter()
    if not pairs:
        raise ConfigError("--data", "no pairs to calibrate on")
    dt = pairs[0].dt
    st = prediction_starts(pairs, settings.horizon, settings.stride, settings.v_min, settings.accel_window_s,
                           settings.leader_accel)
    if st.n < 20:
        raise ConfigError("--v-min", f"only {st.n} prediction starts at v >= {settings.v_min} m/s")
    fold = _assign_folds(pairs, settings.folds, settings.seed)
    k = int(fold.max()) + 1
    start_fold = fold[st.pair_index]
    sources = [p.source for p in pairs]
    start_src = np.array([_label(sources[i]) for i in st.pair_index])
    fits: dict[str, dict[str, Any]] = {}
    cv: dict[str, dict[str, Any]] = {}
    held: dict[str, list[dict[str, float]]] = {}
    total = sum(len(STARTS[m]) for m in settings.models) * (k + 1) * settings.maxiter
    bar = progress_bar(total, "model family (fits x L-BFGS-B iterations)", enabled=settings.progress,
                       dynamic_ncols=True)
    for kind in settings.models:
        bar.set_postfix(model=kind, refresh=True)
        fold_fits = []
        moments: list[Moments | None] = [None] * k
        for f in range(k):
            fit = fit_model(kind, st.subset(start_fold != f), settings, dt, bar)
            # a fit that stopped early: its share of the bar is done
            bar.update(max(len(STARTS[kind]) * settings.maxiter - fit["iterations"], 0))
            fold_fits.append(fit)
            vals = {n: np.array([x]) for n, x in fit["params"].items()}
            moments[f] = predict(kind, vals, st.subset(start_fold == f), settings.horizon, dt, settings.spread)
        full = fit_model(kind, st, settings, dt, bar)
        bar.update(max(len(STARTS[kind]) * settings.maxiter - full["iterations"], 0))
        fits[kind] = full
        held[kind] = [ff["params"] for ff in fold_fits]
        # reassemble the held-out moments in start order
        mo = Moments(*[np.empty((settings.horizon, 1, st.n)) for _ in range(5)])
        for f in range(k):
            m = start_fold == f
            part = moments[f]
            assert part is not None
            for name in ("mv", "ms", "pvv", "pss", "pvs"):
                getattr(mo, name)[:, :, m] = getattr(part, name)
        pooled = scores(mo, st, settings.obs_sd_v, settings.obs_sd_s)
        by_src = {}
        for src in dict.fromkeys(start_src):
            m = start_src == src
            sub = Moments(*[getattr(mo, n)[:, :, m] for n in ("mv", "ms", "pvv", "pss", "pvs")])
            by_src[src] = scores(sub, st.subset(m), settings.obs_sd_v, settings.obs_sd_s)
        cv[kind] = {**pooled, "by_source": by_src,
                    "per_fold": [{"params": ff["params"], "objective": ff["objective"],
                                  "converged": ff["converged"], "at_bound": ff["at_bound"]} for ff in fold_fits]}
    bar.close()
    return FamilyResult(settings, fits, cv, list(pairs), st, time.perf_counter() - t0, held)


CRITERIA = ("rmse_gap@1s", "nll_joint@1s", "cov90_speed@0.5s", "cov90_speed@1s", "cov90_gap@0.5s", "cov90_gap@1s")


def summary_rows(cv: dict[str, Any]) -> dict[str, float]:
    """The comparison's headline numbers of one model's cross-validated scores."""
    out: dict[str, float] = {}
    for key in ("rmse_speed", "rmse_gap", "nll_joint", "nll_gap", "cov50_speed", "cov90_speed", "cov50_gap",
                "cov90_gap"):
        for k in REPORT_STEPS:
            out[f"{key}@{k / 10:g}s"] = at_step(cv, key, k)
    return out


def choose_model(cv: dict[str, dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """The model for ``calibrated.json`` from the cross-validated scores: the one that beats ``const_accel`` on
    more of the two done-when criteria (1 s gap RMSE, 1 s joint NLL), then the lower 1 s joint NLL, then the 90 %
    coverage (speed and gap, 0.5 s and 1 s) closest to 0.90. Returns the name and every model's verdicts."""
    rows = {m: summary_rows(c) for m, c in cv.items()}
    floor = rows.get(FLOOR)
    verdicts: dict[str, Any] = {}
    for m, r in rows.items():
        if m == FLOOR:
            continue
        cov = [r[f"cov90_{q}@{t}s"] for q in ("speed", "gap") for t in ("0.5", "1")]
        verdicts[m] = {
            "beats_floor_gap_rmse_1s": None if floor is None else bool(r["rmse_gap@1s"] < floor["rmse_gap@1s"]),
            "beats_floor_nll_1s": None if floor is None else bool(r["nll_joint@1s"] < floor["nll_joint@1s"]),
            "cov90_in_0.85_0.95": all(0.85 <= c <= 0.95 for c in cov),
            "cov90_worst_miss": float(max(abs(c - 0.90) for c in cov)),
        }
    best = min(verdicts, key=lambda m: (-sum(bool(verdicts[m][k]) for k in ("beats_floor_gap_rmse_1s",
                                                                           "beats_floor_nll_1s")),
                                        rows[m]["nll_joint@1s"], verdicts[m]["cov90_worst_miss"]))
    return best, verdicts
