"""An independent plain-Python implementation of the online leader-model estimator (the compiled one is
``codegen/adapt_template.c``; docs/adaptation.md states the algorithm). Scalar code and numpy's dense solve where
the C uses its own Cholesky, so the two agree to rounding, not by sharing code."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sdhl_runtime.adapt import AdaptOptions as Options
from sdhl_runtime.driver_model import spread_variance

MODELS = ("paper", "fvdm", "ou_fvdm")
# the per-sample information of a typical regressor (u ~ 0.5, v ~ 10 m/s, range rate ~ 1 m/s, a ~ 0.5 m/s^2)
TYPICAL = {"u": 0.25, "v": 100.0, "r": 1.0, "a": 0.25}


def clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


@dataclass
class Estimator:
    model: str
    prior: dict  # v0, beta, s_c, alpha, sigma0, lam, tau_r
    dt: float = 0.1
    a_min: float = -5.0
    a_max: float = 3.0
    opt: Options = field(default_factory=Options)
    hv_gap_var: float = 0.0  # the HV's share of the predicted gap's variance (not scaled by sigma0)
    spread: str = "sqrt_v"  # the leader model's spread (config.SPREADS): the regression's noise weights

    def __post_init__(self) -> None:
        self.m = MODELS.index(self.model)
        self.names = {0: ("u", "v"), 1: ("u", "v", "r"), 2: ("u", "v", "r", "a")}[self.m]
        self.np = len(self.names)
        self.rho = 1.0 - self.dt / self.opt.memory_s
        self.rho_fade = 1.0 - self.dt / self.opt.fade_s
        self.n_init = self.opt.prior_samples + 1.0 / (1.0 - self.rho)
        self.D = np.diag([TYPICAL[n] for n in self.names])
        self.theta0 = self._theta_of(self.prior)
        self.H = round(1.0 / self.dt)  # the step's prediction horizon (PRED_HORIZON_S)
        self.reset()

    # parameters <-> regression coefficients
    def _theta_of(self, p: dict) -> np.ndarray:
        b, v0, lam = p["beta"], p["v0"], p["lam"]
        if self.m == 2:
            k = self.dt / p["tau_r"]
            return np.array([k * b * v0, -k * b, k * lam, -k])
        if self.m == 1:
            return np.array([b * v0, -b, lam])
        return np.array([b * v0, -b])

    def _params_of(self, th: np.ndarray) -> dict:
        o, p = self.opt, dict(self.prior)
        if self.m == 2:
            k = clamp(-th[3], self.dt / o.tau_r[1], self.dt / o.tau_r[0])
            p["tau_r"] = self.dt / k
        else:
            k = 1.0
        p["beta"] = clamp(-th[1] / k, *o.beta)
        p["v0"] = clamp(th[0] / (k * p["beta"]), *o.v0)
        if self.m >= 1:
            p["lam"] = clamp(th[2] / k, *o.lam)
        return p

    def reset(self) -> None:
        self.R = self.n_init * self.D.copy()
        self.b = self.n_init * self.D @ self.theta0
        self.S = self.n_init * self.prior["sigma0"] ** 2
        self.N = self.n_init
        self.params = dict(self.prior)
        self.prev = None
        self.ring: list = []  # the tree's forecasts (v_hat, var_v, s_hat, var_s per unit sigma0^2), oldest first
        self.updates = self.frozen = self.scored = 0

    def interrupt(self) -> None:
        self.prev = None
        self.ring = []

    def u(self, s: float) -> float:
        p = self.prior
        return 0.5 * (math.tanh(s / p["s_c"] - p["alpha"]) + math.tanh(p["alpha"]))

    def regressor(self, x) -> np.ndarray:
        v, a, s, r = x
        vals = {"u": self.u(s), "v": v, "r": r, "a": a}
        return np.array([vals[n] for n in self.names])

    def update(self, x, prev_prediction=None) -> dict:
        """Take the leader sample ``x = (v, a, radar_gap, range_rate)`` and the tree's prediction of the step on the
        previous sample (mean speed, its sd, mean gap, its sd; None: no step); return the parameters to use now."""
        o = self.opt
        v, a, s, r = x
        if self.prev is not None:
            # 1. the previous step's forecast joins the ring, per unit sigma0
            used = self.params["sigma0"]
            ok = prev_prediction is not None and self.prev[0] >= o.v_min and used > 0.0
            if ok:
                mv, sv, mg, sg = prev_prediction
                # the tree's own share of the gap's variance, per unit sigma0^2
                self.ring.append((mv, (sv / used) ** 2, mg, max((sg / used) ** 2 - self.hv_gap_var / used**2, 0.0)))
            else:
                self.ring.append((0.0, 0.0, 0.0, 0.0))
            # 2. the one made H steps ago, against this sample
            if len(self.ring) == self.H:
                vh, varv, sh, vars_ = self.ring.pop(0)
                if varv > 0.0 and (vars_ > 0.0 or self.hv_gap_var > 0.0):
                    if self.hv_gap_var > 0.0:  # the gap's spread is mostly the HV's: sigma0 from the speed alone
                        z2 = min((v - vh) ** 2 / varv, o.z2_cap)
                    else:
                        z2 = 0.5 * (min((v - vh) ** 2 / varv, o.z2_cap) + min((s - sh) ** 2 / vars_, o.z2_cap))
                    self.S = self.rho * self.S + (1 - self.rho) * o.prior_samples * self.prior["sigma0"] ** 2 + z2
                    self.N = self.rho * self.N + (1 - self.rho) * o.prior_samples + 1.0
                    self.scored += 1
                else:
                    f = self.rho_fade
                    self.S = f * self.S + (1 - f) * self.n_init * self.prior["sigma0"] ** 2
                    self.N = f * self.N + (1 - f) * self.n_init
            # 3. the mean dynamics from the last transition
            pv, pa, ps, pr = self.prev
            informative = pv >= o.v_min and (abs(pa) > o.excitation or abs(a) > o.excitation
                                             or abs(pr) > 4 * o.excitation)
            if informative and o.adapt_mean:
                phi = self.regressor(self.prev)
                y = a - pa if self.m == 2 else a
                w = 1.0 / (spread_variance(self.spread, max(pv, o.v_min)) * self.dt)
                self.R = self.rho * self.R + (1 - self.rho) * o.prior_samples * self.D + w * np.outer(phi, phi)
                self.b = self.rho * self.b + (1 - self.rho) * o.prior_samples * self.D @ self.theta0 + w * phi * y
                self.updates += 1
            elif not informative:
                f = self.rho_fade
                self.R = f * self.R + (1 - f) * self.n_init * self.D
                self.b = f * self.b + (1 - f) * self.n_init * self.D @ self.theta0
                self.frozen += 1
        # 4. the parameters
        p = self._params_of(np.linalg.solve(self.R, self.b)) if o.adapt_mean else dict(self.prior)
        p["sigma0"] = clamp(math.sqrt(self.S / self.N), *o.sigma0)
        self.params = p
        self.prev = x
        return p
