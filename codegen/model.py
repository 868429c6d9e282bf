"""Prediction model of one follower (Definition 1, eq. 6-9) in numpy: the matrices codegen bakes into C.

State ``x = [h_L* - h_L, dv_L, h_P* - h_P, dv_P, a]`` (named indices below), input ``u`` (desired acceleration),
disturbance ``w = [a_L, a_P]``; Euler discretisation with step ``dt`` and first-order actuator lag ``tau_a``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sdhl_runtime.config import SdhlConfig

# Named state indices (Definition 1).
GAP_ERR_LEADER, DV_LEADER, GAP_ERR_PRED, DV_PRED, ACCEL = range(5)
NX = 5


@dataclass(frozen=True)
class LinearModel:
    A: np.ndarray  # (5, 5)
    B: np.ndarray  # (5,)
    C: np.ndarray  # (5, 2)

    @classmethod
    def from_config(cls, config: SdhlConfig) -> "LinearModel":
        dt, tau = config.vehicle.dt, config.vehicle.tau_a
        Ac = np.zeros((NX, NX))
        Ac[GAP_ERR_LEADER, DV_LEADER] = -1.0  # d/dt (h* - h_L) = -(v_L - v)
        Ac[DV_LEADER, ACCEL] = -1.0  # d/dt (v_L - v) = a_L - a
        Ac[GAP_ERR_PRED, DV_PRED] = -1.0
        Ac[DV_PRED, ACCEL] = -1.0
        Ac[ACCEL, ACCEL] = -1.0 / tau
        A = np.eye(NX) + dt * Ac
        B = np.zeros(NX)
        B[ACCEL] = dt / tau
        C = np.zeros((NX, 2))
        C[DV_LEADER, 0] = dt
        C[DV_PRED, 1] = dt
        return cls(A=A, B=B, C=C)

    def input_response(self, horizon: int) -> np.ndarray:
        return input_response(self.A, self.B, horizon)


def input_response(A: np.ndarray, B: np.ndarray, horizon: int) -> np.ndarray:
    """Gamma[d-1] (n x N) of ``x+ = A x + B u``: d x_d / d U for depth d = 1..N; column k is A^(d-1-k) B for k < d."""
    gamma = np.zeros((horizon, A.shape[0], horizon))
    for d in range(1, horizon + 1):
        for k in range(d):
            gamma[d - 1, :, k] = np.linalg.matrix_power(A, d - 1 - k) @ B
    return gamma
