"""Deterministic replay of the driver model behind real leaders, vectorised over pairs and parameter sets.

Each follower starts from its recorded state and is integrated with the deterministic part of eq. 11,

``v(k+1) = max(v(k) + dt * beta * (v_op(gap(k)) - v(k)), 0)``,
``x(k+1) = x(k) + dt * (v(k) + v(k+1)) / 2``,  ``gap(k) = r_L(k) - x(k)``,

where ``r_L`` is the recorded leader's rear bumper in the follower's frame (:meth:`Pair.leader_rear_position`).
Speed is clipped at 0 because ``v_op(s) < 0`` for a negative gap would make the follower reverse; a negative
simulated gap (a collision) is not clipped but returned as a penalty term, so that the fit steers away from it.

The time loop is the only Python loop. Pairs are sorted by length and the arrays shrink as pairs end, so a
call with ``M`` parameter sets on ``P`` pairs costs about ``T_max`` steps of ~20 numpy operations on at most
``M x P`` numbers; the per-step overhead dominates for small ``M``, which is why callers batch whole DE
populations and bootstrap stencils into one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .calib_data import Pair


@dataclass(frozen=True)
class TrajectoryErrors:
    """Per parameter set (rows) and pair (columns, in the order given): sums over steps 1..n-1."""

    gap_sq: np.ndarray  # sum of (gap_sim - gap)^2, m^2
    speed_sq: np.ndarray  # sum of (v_sim - v)^2, (m/s)^2
    collision: np.ndarray  # sum of max(-gap_sim, 0), m
    steps: np.ndarray  # n - 1 per pair


class TrajectoryBatch:
    """Recorded pairs laid out time-major for the batched replay."""

    def __init__(self, pairs: Sequence[Pair]) -> None:
        if not pairs:
            raise ValueError("no pairs")
        self.dt = pairs[0].dt
        lengths = np.array([p.n for p in pairs])
        self.order = np.argsort(-lengths, kind="stable")  # longest first
        self.lengths = lengths[self.order]
        n_pairs, t_max = len(pairs), int(self.lengths[0])
        self.x_obs = np.zeros((t_max, n_pairs))
        self.v_obs = np.zeros((t_max, n_pairs))
        self.r_leader = np.zeros((t_max, n_pairs))
        for col, i in enumerate(self.order):
            p = pairs[i]
            self.x_obs[: p.n, col] = p.follower_distance()
            self.v_obs[: p.n, col] = p.v_follower
            self.r_leader[: p.n, col] = p.leader_rear_position()
        self.n_pairs = n_pairs
        # active[k] = number of pairs that still have a sample at k + 1
        self.active = np.searchsorted(-self.lengths, -(np.arange(t_max) + 2), side="right")

    def errors(self, theta: np.ndarray) -> TrajectoryErrors:
        """Errors of ``theta`` (shape (M, 4): v0, beta, s_c, alpha) on every pair."""
        return self._run(np.atleast_2d(np.asarray(theta, dtype=float)), record=False)[0]

    def simulate(self, theta: Sequence[float]) -> list[tuple[np.ndarray, np.ndarray]]:
        """(v_sim, gap_sim) of one parameter set for every pair, in the order given."""
        return self._run(np.atleast_2d(np.asarray(theta, dtype=float))[:1], record=True)[1]

    def _run(self, theta: np.ndarray, record: bool
             ) -> tuple[TrajectoryErrors, list[tuple[np.ndarray, np.ndarray]]]:
        m = theta.shape[0]
        v0, beta, s_c, alpha = (theta[:, i : i + 1] for i in range(4))
        half_v0 = v0 / 2.0
        inv_sc = 1.0 / s_c
        offset = half_v0 * np.tanh(alpha)
        beta_dt = beta * self.dt
        half_dt = 0.5 * self.dt
        n = self.n_pairs
        v = np.repeat(self.v_obs[0:1, :], m, axis=0)
        x = np.zeros((m, n))
        gap = self.r_leader[0][None, :] - x
        acc_g, acc_v, acc_c = np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, n))
        res_g, res_v, res_c = np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, n))
        u, w = np.empty((m, n)), np.empty((m, n))
        t_rec = self.x_obs.shape[0] if record else 1
        v_rec, g_rec = np.zeros((t_rec, n)), np.zeros((t_rec, n))
        v_rec[0], g_rec[0] = v[0], gap[0]
        for k in range(self.x_obs.shape[0] - 1):
            nk = int(self.active[k])
            if nk < n:  # pairs nk..n-1 ended at sample k: store their sums, shrink the state
                res_g[:, nk:n], res_v[:, nk:n], res_c[:, nk:n] = acc_g[:, nk:], acc_v[:, nk:], acc_c[:, nk:]
                n = nk
                v, x, gap = v[:, :n].copy(), x[:, :n].copy(), gap[:, :n].copy()
                acc_g, acc_v, acc_c = acc_g[:, :n].copy(), acc_v[:, :n].copy(), acc_c[:, :n].copy()
                u, w = u[:, :n].copy(), w[:, :n].copy()
            # u = v(k+1) = v + beta*dt*(v_op(gap) - v), v_op(s) = v0/2*(tanh(s/s_c - alpha) + tanh(alpha))
            np.multiply(gap, inv_sc, out=u)
            u -= alpha
            np.tanh(u, out=u)
            u *= half_v0
            u += offset
            u -= v
            u *= beta_dt
            u += v
            np.maximum(u, 0.0, out=u)
            np.add(v, u, out=w)
            w *= half_dt
            x += w
            v, u = u, v
            np.subtract(self.r_leader[k + 1, :n], x, out=gap)
            np.subtract(self.x_obs[k + 1, :n], x, out=w)  # gap_sim - gap_obs = x_obs - x_sim
            w *= w
            acc_g += w
            np.subtract(v, self.v_obs[k + 1, :n], out=w)
            w *= w
            acc_v += w
            np.minimum(gap, 0.0, out=w)
            acc_c -= w
            if record:
                v_rec[k + 1, :n], g_rec[k + 1, :n] = v[0], gap[0]
        res_g[:, :n], res_v[:, :n], res_c[:, :n] = acc_g, acc_v, acc_c
        inverse = np.argsort(self.order)
        errors = TrajectoryErrors(res_g[:, inverse], res_v[:, inverse], res_c[:, inverse],
                                  (self.lengths - 1)[inverse].astype(float))
        traces = [(v_rec[: self.lengths[c], c].copy(), g_rec[: self.lengths[c], c].copy()) for c in inverse] \
            if record else []
        return errors, traces
