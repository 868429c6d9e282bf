"""An independent plain-Python implementation of the online leader-model estimator (the compiled one is
``codegen/adapt_template.c``; docs/adaptation.md states the algorithm). Scalar code and numpy's dense solve where
the C uses its own Cholesky, so the two agree to rounding, not by sharing code."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sdhl_runtime.adapt import AdaptOptions as Options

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

    def __post_init__(self) -> None:
        self.m = MODELS.index(self.model)
        self.names = {0: ("u", "v"), 1: ("u", "v", "r"), 2: ("u", "v", "r", "a")}[self.m]
        self.np = len(self.names)
        self.rho = 1.0 - self.dt / self.opt.memory_s
        self.rho_fade = 1.0 - self.dt / self.opt.fade_s
        self.n_init = self.opt.prior_samples + 1.0 / (1.0 - self.rho)
        self.D = np.diag([TYPICAL[n] for n in self.names])
        self.theta0 = self._theta_of(self.prior)
        self.H = round(self.opt.horizon_s / self.dt)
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
        self.ring: list = []  # (v_hat, var_v, s_hat, var_s) of the last H steps, oldest first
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

    def forecast(self, x, p: dict) -> tuple[float, float, float, float]:
        """Mean path and unit-noise variances of the leader's speed and radar gap H steps ahead."""
        v, a, s, r = x
        vhv = v + r
        k = self.dt / p["tau_r"] if self.m == 2 else 1.0
        P = np.zeros((3, 3))  # (a, v, s)
        for _ in range(self.H):
            z = s / p["s_c"] - p["alpha"]
            tgt = p["beta"] * (p["v0"] / 2.0 * (math.tanh(z) + math.tanh(p["alpha"])) - v)
            gv, gs = -p["beta"], p["beta"] * p["v0"] / 2.0 / math.cosh(z) ** 2 / p["s_c"]
            if self.m >= 1:
                tgt += p["lam"] * (vhv - v)
                gv -= p["lam"]
                if not self.a_min <= tgt <= self.a_max:
                    gv = gs = 0.0
                tgt = clamp(tgt, self.a_min, self.a_max)
            ka = (1.0 - k) if self.m == 2 else 0.0
            kt = k if self.m == 2 else 1.0
            F = np.array([[ka, kt * gv, kt * gs], [0.0, 0.0, 0.0], [0.0, -self.dt, 1.0]])
            F[1] = np.array([0.0, 1.0, 0.0]) + self.dt * F[0]
            q = max(v, 0.0) * self.dt
            Q = np.array([[1.0, self.dt, 0.0], [self.dt, self.dt ** 2, 0.0], [0.0, 0.0, 0.0]]) * q
            P = F @ P @ F.T + Q
            a_new = a + k * (tgt - a) if self.m == 2 else tgt
            s = s + self.dt * (vhv - v)
            v = max(v + self.dt * a_new, 0.0)
            a = a_new
        return v, P[1, 1], s, P[2, 2]

    def update(self, x) -> dict:
        """Take the leader sample ``x = (v, a, radar_gap, range_rate)``; return the parameters to use now."""
        o = self.opt
        v, a, s, r = x
        # 1. score the forecast made H steps ago
        if len(self.ring) == self.H:
            vh, varv, sh, vars_ = self.ring[0]
            if varv > 0.0 and vars_ > 0.0:
                z2 = 0.5 * (min((v - vh) ** 2 / varv, o.z2_cap) + min((s - sh) ** 2 / vars_, o.z2_cap))
                self.S = self.rho * self.S + (1 - self.rho) * o.prior_samples * self.prior["sigma0"] ** 2 + z2
                self.N = self.rho * self.N + (1 - self.rho) * o.prior_samples + 1.0
                self.scored += 1
            else:  # a forecast from standstill has no spread to compare with: the evidence fades
                f = self.rho_fade
                self.S = f * self.S + (1 - f) * self.n_init * self.prior["sigma0"] ** 2
                self.N = f * self.N + (1 - f) * self.n_init
        # 2. the mean dynamics from the last transition
        informative = False
        if self.prev is not None:
            pv, pa, ps, pr = self.prev
            informative = pv >= o.v_min and (abs(pa) > o.excitation or abs(a) > o.excitation
                                             or abs(pr) > 4 * o.excitation)
            if informative and o.adapt_mean:
                phi = self.regressor(self.prev)
                y = a - pa if self.m == 2 else a
                w = 1.0 / (max(pv, o.v_min) * self.dt)
                self.R = self.rho * self.R + (1 - self.rho) * o.prior_samples * self.D + w * np.outer(phi, phi)
                self.b = self.rho * self.b + (1 - self.rho) * o.prior_samples * self.D @ self.theta0 + w * phi * y
                self.updates += 1
        if self.prev is not None and not informative:
            f = self.rho_fade
            self.R = f * self.R + (1 - f) * self.n_init * self.D
            self.b = f * self.b + (1 - f) * self.n_init * self.D @ self.theta0
            self.frozen += 1
        # 3. the parameters
        p = self._params_of(np.linalg.solve(self.R, self.b)) if o.adapt_mean else dict(self.prior)
        p["sigma0"] = clamp(math.sqrt(self.S / self.N), *o.sigma0)
        self.params = p
        # 4. this step's forecast
        fc = self.forecast(x, p)
        self.ring.append(fc if v >= o.v_min else (fc[0], 0.0, fc[2], 0.0))
        if len(self.ring) > self.H:
            self.ring.pop(0)
        self.prev = x
        return p
