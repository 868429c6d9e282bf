"""Peer QP solvers for ``sdhl profile``: the same SDHL problem, solved by general-purpose tools from Python.

Every peer solves the slack form of eq. 16 (eq. 26-29) that :func:`codegen.reference.solve_reference` builds,
from the reference's node-by-node matrices (:func:`codegen.reference.node_qp`), on variables
``x = [U_0 .. U_{N-1}, t_1 .. t_{n_max-1}]``:

    min 1/2 U'HU + g'U + sum_i M pi_i t_i   s.t.   t_i >= G_i(3) U + f_i(3) - e,  t_i >= 0,  a_min <= U <= a_max.

The peers are set up the way a careful user would run them in a control loop: the problem's *structure* is fixed
per tree size and built once (untimed, reported as ``setup_us``), and each control step only passes new numbers.
To make the structure independent of the state it is padded: the inputs beyond the tree's depth get an identity
block in H and no other coupling (so they come out 0 and do not affect U_0), and slack rows of nodes the tree
does not have get ``t >= -1`` with weight 1 (so their slack is 0). This leaves the solution of the real part
unchanged. What each peer's timing includes is stated in :data:`PEERS` (``timed``).

* ``casadi``: CasADi's low-level QP interface (``casadi.conic``, the numeric form of ``qpsol``) with the qpOASES
  plugin shipped in the casadi wheel, no code generation; timed: one call from Python (numpy to DM conversion,
  qpOASES cold start, result back to numpy).
* ``cvxpy``: the slack form written in cvxpy with parameters (DPP, so it is canonicalised once), solved by
  Clarabel at 1e-10 tolerances; timed: ``Problem.solve`` (parameter mapping, Clarabel, unpacking).
* ``osqp``: OSQP (ADMM) on the same matrices, eps 1e-10, solution polishing on, warm start off; timed: ``update``
  of the numbers (which refactors the KKT matrix) plus ``solve``.

Imports of casadi, cvxpy and osqp are inside the functions, so importing this module costs numpy only.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.state import ControllerInput

from .model import GAP_ERR_PRED
from .reference import node_qp

# Absent slack rows (nodes the tree does not have): t >= ABSENT_OFFSET with weight ABSENT_COST, so t = 0.
ABSENT_OFFSET = -1.0
ABSENT_COST = 1.0


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """qpOASES prints its licence banner on C's stdout when an instance is created: keep ``--json`` output clean."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # an in-memory stream (e.g. captured): C cannot write to it
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


@dataclass(frozen=True)
class SlackQP:
    """The padded slack form of one state: 1/2 U'HU + g'U + cost't, t >= Gg U + off, t >= 0, lb <= U <= ub."""

    H: np.ndarray  # (N, N), identity on the inputs beyond the tree depth
    g: np.ndarray  # (N,)
    cost: np.ndarray  # (m,) M * pi_i, or ABSENT_COST
    Gg: np.ndarray  # (m, N) row of Gamma for the predecessor-gap error of node i
    off: np.ndarray  # (m,) f_i(3) - e, or ABSENT_OFFSET
    a_min: float
    a_max: float
    depth: int  # inputs some node depends on

    @property
    def n_inputs(self) -> int:
        return self.H.shape[0]

    @property
    def n_slacks(self) -> int:
        return self.cost.shape[0]


def slack_form(config: SdhlConfig, state: ControllerInput) -> SlackQP:
    """The padded slack form of ``state`` from the reference's node-by-node matrices."""
    qp = node_qp(config, state)
    N = config.tree.horizon
    D = qp.n_inputs
    H, g, _ = qp.quadratic()
    H = H.copy()
    g = g.copy()
    H[D:, :] = 0.0
    H[:, D:] = 0.0
    H[D:, D:] = np.eye(N - D)
    g[D:] = 0.0
    m = config.n_nodes - 1 if config.hinge_weight > 0 else 0
    cost = np.full(m, ABSENT_COST)
    off = np.full(m, ABSENT_OFFSET)
    Gg = np.zeros((m, N))
    t = qp.tree
    weight = qp.weights()
    for i in range(1, t.n if m else 0):
        cost[i - 1] = config.hinge_weight * weight[i]
        off[i - 1] = qp.free[i][GAP_ERR_PRED] - config.weights.e
        Gg[i - 1, :D] = qp.G[i][GAP_ERR_PRED, :D]
    return SlackQP(H, g, cost, Gg, off, *config.vehicle.command_bounds(state.v), D)


def _full_U(x: np.ndarray, depth: int) -> np.ndarray:
    """U as the compiled step returns it: the inputs beyond the depth hold the last used one."""
    U = np.array(x, dtype=float)
    U[depth:] = U[depth - 1] if depth > 0 else 0.0
    return U


@dataclass(frozen=True)
class PeerSolution:
    U: np.ndarray  # (N,)
    status: str
    time_us: float  # the timed part (see Peer.timed)
    solver_us: float | None = None  # the solver's own report of its time, where it gives one


class Peer:
    """One peer solver at one tree size: ``setup`` once (untimed), then ``solve(qp)`` per state."""

    name: str = ""
    solver: str = ""
    timed: str = ""

    def __init__(self, config: SdhlConfig) -> None:
        self.config = config
        self.N = config.tree.horizon
        self.m = config.n_nodes - 1 if config.hinge_weight > 0 else 0
        t0 = time.perf_counter_ns()
        self._setup()
        self.setup_us = (time.perf_counter_ns() - t0) / 1e3

    def _setup(self) -> None:
        raise NotImplementedError

    def solve(self, qp: SlackQP) -> PeerSolution:
        raise NotImplementedError


class CasadiPeer(Peer):
    name = "casadi"
    solver = "qpOASES via casadi.conic (no code generation)"
    timed = "one call of the casadi Function from Python: numpy->DM, qpOASES cold start, result->numpy"

    def _setup(self) -> None:
        import casadi as ca

        N, m = self.N, self.m
        nx = N + m
        # H: dense input block; A: [Gg | -I], Gg dense so the pattern does not depend on the state.
        h_sp = ca.Sparsity.dense(N, N)
        h_sp.enlargeRows(nx, list(range(N)))
        h_sp.enlargeColumns(nx, list(range(N)))
        a_sp = ca.horzcat(ca.Sparsity.dense(m, N), ca.Sparsity.diag(m)) if m else ca.Sparsity(0, nx)
        opts = {"printLevel": "none", "error_on_fail": False, "verbose": False}
        with _quiet_stdout():
            self._f = ca.conic("sdhl_peer", "qpoases", {"h": h_sp, "a": a_sp}, opts)
        self._ca = ca
        self._h_sp, self._a_sp = h_sp, a_sp

    def solve(self, qp: SlackQP) -> PeerSolution:
        ca = self._ca
        N, m = self.N, self.m
        nx = N + m
        t0 = time.perf_counter_ns()
        # nonzeros in CasADi's (column-major) order of the fixed patterns
        h = ca.DM(self._h_sp, qp.H.ravel(order="F"))
        a = ca.DM(self._a_sp, np.concatenate([qp.Gg.ravel(order="F"), -np.ones(m)])) if m else ca.DM(0, nx)
        lbx = np.concatenate([np.full(N, qp.a_min), np.zeros(m)])
        ubx = np.concatenate([np.full(N, qp.a_max), np.full(m, np.inf)])
        res = self._f(h=h, g=np.concatenate([qp.g, qp.cost]), a=a, lba=-np.inf, uba=-qp.off, lbx=lbx, ubx=ubx)
        x = np.array(res["x"]).ravel()
        elapsed = (time.perf_counter_ns() - t0) / 1e3
        stats = self._f.stats()
        status = "ok" if stats.get("success", False) else str(stats.get("return_status", "failed"))
        solver_s = stats.get("t_wall_solver")
        return PeerSolution(_full_U(x[:N], qp.depth), status, elapsed, None if solver_s is None else solver_s * 1e6)


class CvxpyPeer(Peer):
    name = "cvxpy"
    solver = "cvxpy (DPP parameters) + Clarabel, tolerances 1e-10"
    timed = "Problem.solve: parameter mapping (canonicalised once at setup), Clarabel, unpacking"

    def _setup(self) -> None:
        import cvxpy as cp

        N, m = self.N, self.m
        self._cp = cp
        self._U = cp.Variable(N)
        self._L = cp.Parameter((N, N))  # H = L L': 1/2 U'HU = 1/2 |L'U|^2 keeps the problem DPP
        self._g = cp.Parameter(N)
        objective = 0.5 * cp.sum_squares(self._L.T @ self._U) + self._g @ self._U
        constraints = [self._U >= self.config.vehicle.a_min, self._U <= self.config.vehicle.a_max]
        if m:
            self._t = cp.Variable(m)
            self._c = cp.Parameter(m, nonneg=True)
            self._Gg = cp.Parameter((m, N))
            self._off = cp.Parameter(m)
            objective = objective + self._c @ self._t
            constraints += [self._t >= self._Gg @ self._U + self._off, self._t >= 0]
        self._prob = cp.Problem(cp.Minimize(objective), constraints)
        if not self._prob.is_dpp():  # pragma: no cover - a formulation error, not a runtime condition
            raise RuntimeError("cvxpy peer formulation is not DPP")
        # canonicalise now (it is cached for every later solve): a neutral instance
        self._assign(SlackQP(np.eye(N), np.zeros(N), np.full(m, ABSENT_COST), np.zeros((m, N)),
                             np.full(m, ABSENT_OFFSET), self.config.vehicle.a_min, self.config.vehicle.a_max, N))
        self._prob.solve(**self._opts())

    def _opts(self) -> dict[str, Any]:
        return {"solver": self._cp.CLARABEL, "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10,
                "tol_ktratio": 1e-9, "max_iter": 200}

    def _assign(self, qp: SlackQP) -> None:
        self._L.value = np.linalg.cholesky(qp.H)
        self._g.value = qp.g
        if self.m:
            self._c.value = qp.cost
            self._Gg.value = qp.Gg
            self._off.value = qp.off

    def solve(self, qp: SlackQP) -> PeerSolution:
        t0 = time.perf_counter_ns()
        self._assign(qp)
        self._prob.solve(**self._opts())
        x = np.array(self._U.value, dtype=float)
        elapsed = (time.perf_counter_ns() - t0) / 1e3
        status = str(self._prob.status)
        solver_s = self._prob.solver_stats.solve_time if self._prob.solver_stats else None
        return PeerSolution(_full_U(x, qp.depth), "ok" if status == "optimal" else status, elapsed,
                            None if solver_s is None else solver_s * 1e6)


class OsqpPeer(Peer):
    name = "osqp"
    solver = "OSQP (ADMM), eps_abs = eps_rel = 1e-10, polishing on, warm start off"
    timed = "update of P, q, A, l, u (KKT refactorisation) + solve, cold start, from Python"

    def _setup(self) -> None:
        from importlib.metadata import version

        import osqp
        import scipy.sparse as sp

        N, m = self.N, self.m
        nx = N + m
        self._sp = sp
        # P: upper triangle of the dense input block; A = [[Gg, -I], [I_N, 0], [0, I_m]], Gg dense.
        P = sp.csc_matrix(np.triu(np.ones((N, N))), shape=(N, N))
        self._P_pattern = sp.block_diag([P, sp.csc_matrix((m, m))], format="csc")
        rows_g = np.hstack([np.ones((m, N)), -np.eye(m)])
        pattern = np.vstack([rows_g, np.hstack([np.eye(N), np.zeros((N, m))]),
                             np.hstack([np.zeros((m, N)), np.eye(m)])])
        self._A_pattern = sp.csc_matrix(pattern)
        self._A_pattern.sort_indices()
        self._P_pattern.sort_indices()
        self._nx = nx
        # OSQP 1.x renamed "polish" and "warm_start", and raises on failure unless told not to
        v1 = int(version("osqp").split(".")[0]) >= 1
        names = {"polishing": True, "warm_starting": False} if v1 else {"polish": True, "warm_start": False}
        self._solver = osqp.OSQP()
        self._solver.setup(self._P_pattern, np.zeros(nx), self._A_pattern, -np.ones(pattern.shape[0]),
                           np.ones(pattern.shape[0]), verbose=False, eps_abs=1e-10, eps_rel=1e-10,
                           polish_refine_iter=10, max_iter=100000, **names)
        self._solve_kwargs = {"raise_error": False} if v1 else {}

    def _values(self, pattern: Any, dense: np.ndarray) -> np.ndarray:
        coo = pattern.tocoo()
        # csc data order: column-major over the stored pattern
        order = np.lexsort((coo.row, coo.col))
        return dense[coo.row[order], coo.col[order]]

    def solve(self, qp: SlackQP) -> PeerSolution:
        N, m = self.N, self.m
        t0 = time.perf_counter_ns()
        Pd = np.zeros((self._nx, self._nx))
        Pd[:N, :N] = qp.H
        Ad = np.zeros(self._A_pattern.shape)
        Ad[:m, :N] = qp.Gg
        Ad[:m, N:] = -np.eye(m)
        Ad[m:m + N, :N] = np.eye(N)
        Ad[m + N:, N:] = np.eye(m)
        lo = np.concatenate([np.full(m, -np.inf), np.full(N, qp.a_min), np.zeros(m)])
        hi = np.concatenate([-qp.off, np.full(N, qp.a_max), np.full(m, np.inf)])
        self._solver.update(Px=self._values(self._P_pattern, Pd), Ax=self._values(self._A_pattern, Ad),
                            q=np.concatenate([qp.g, qp.cost]), l=lo, u=hi)
        res = self._solver.solve(**self._solve_kwargs)
        x = np.array(res.x, dtype=float)
        elapsed = (time.perf_counter_ns() - t0) / 1e3
        status = str(res.info.status)
        ok = status == "solved" and int(res.info.status_polish) == 1
        label = "ok" if ok else (f"{status} (polish failed)" if status == "solved" else status)
        return PeerSolution(_full_U(x[:N], qp.depth), label, elapsed, res.info.run_time * 1e6)


PEERS: dict[str, type[Peer]] = {"casadi": CasadiPeer, "cvxpy": CvxpyPeer, "osqp": OsqpPeer}


@dataclass(frozen=True)
class PeerRun:
    """One peer at one size over a set of states: timings and the largest disagreement with ours on u0."""

    name: str
    solver: str
    timed: str
    setup_us: float
    times_us: list[float]
    solver_times_us: list[float]
    u0_errors: list[float]  # |u0_peer - u0_ours| per state
    failures: list[str]  # status of each state that was not "ok"


def run_peer(name: str, config: SdhlConfig, states: Sequence[ControllerInput], ours_u0: Sequence[float],
             repeat: int = 3, qps: Sequence[SlackQP] | None = None,
             progress: Callable[[], None] | None = None) -> PeerRun:
    """Solve every state ``repeat`` times with peer ``name``; compare its u0 with ``ours_u0``."""
    if name not in PEERS:
        raise KeyError(name)
    peer = PEERS[name](config)
    qps = list(qps) if qps is not None else [slack_form(config, s) for s in states]
    times: list[float] = []
    solver_times: list[float] = []
    errors: list[float] = []
    failures: list[str] = []
    for qp, u0 in zip(qps, ours_u0):
        sol = None
        for _ in range(max(1, repeat)):
            sol = peer.solve(qp)
            times.append(sol.time_us)
            if sol.solver_us is not None:
                solver_times.append(sol.solver_us)
        assert sol is not None
        if sol.status != "ok":
            failures.append(sol.status)
        errors.append(abs(float(sol.U[0]) - float(u0)))
        if progress is not None:
            progress()
    return PeerRun(peer.name, peer.solver, peer.timed, peer.setup_us, times, solver_times, errors, failures)
