"""Like-for-like compiled peers for ``sdhl profile``: *our* condensed QP, solved by compiled QP solvers.

The Python-level peers of :mod:`codegen.peers` solve the reference's per-node slack form through their Python
front ends; their times are mostly modelling and wrapper work. These peers get exactly the QP our interior-point
method solves in the compiled step -- after condensing and after the hinge rows are merged (the library exports
it: ``Controller.condensed`` and ``Controller.hinge_rows``), in the variables ``x = [U (n), t (nh)]``:

    min 1/2 U'HU + g'U + sum_j c_j t_j   s.t.  t_j - h_{d(j)}.U >= off_j,  t_j >= 0,  a_min <= U <= a_max,

and each is timed by its own clock, so that only QP time is compared:

* ``ours``: the interior-point method of the step, its QP phase timed in C (``StepResult.solve_us``);
* ``daqp``: DAQP (dual active set, C), the step's own backup, called in C on the workspace's QP and timed in C
  (``Controller.solve_backup``; setup, the proximal passes and the solve);
* ``piqp``: PIQP's dense solver (proximal interior point, C++), ``result.info.run_time`` (setup + solve);
* ``proxsuite``: ProxSuite's ProxQP dense (proximal augmented Lagrangian, C++), ``results.info.run_time``
  (setup + solve).

Each peer is set up anew for every QP, as the step's QP changes shape with the tree (the number of merged rows
and of reached depths). Imports of piqp and proxsuite are inside the functions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sdhl_runtime.solver import Controller
from sdhl_runtime.state import ControllerInput

COMPILED_PEERS = ("daqp", "piqp", "proxsuite")
TIMED = {
    "ours": "QP phase of the compiled step, C clock",
    "daqp": "DAQP in C on the workspace's QP, C clock (setup + proximal passes + solve)",
    "piqp": "PIQP dense, its own run_time (setup + solve)",
    "proxsuite": "ProxQP dense, its own run_time (setup + solve)",
}


@dataclass(frozen=True)
class CondensedQP:
    """The QP of one step as the compiled IPM sees it (dense, variables [U, t])."""

    H: np.ndarray  # (n, n)
    g: np.ndarray  # (n,)
    rows: np.ndarray  # (nh, n): h_{d(j)} of each merged hinge row
    offset: np.ndarray  # (nh,)
    weight: np.ndarray  # (nh,)
    a_min: float
    a_max: float

    @property
    def n(self) -> int:
        return len(self.g)

    @property
    def nh(self) -> int:
        return len(self.offset)

    def objective(self, U: np.ndarray) -> float:
        """The QP's objective at U with the hinge's true max() (the slacks at their optimum)."""
        hinge = np.maximum(self.rows @ U + self.offset, 0.0)
        return float(0.5 * U @ self.H @ U + self.g @ U + self.weight @ hinge)


def condensed_qp(ctrl: Controller, depth: int) -> CondensedQP:
    """The QP of ``ctrl``'s last step, restricted to the ``depth`` inputs the tree reaches."""
    H, g, _, _ = ctrl.condensed()
    row_depth, off, cost, gap_rows = ctrl.hinge_rows()
    gr = np.array(gap_rows)
    rows = np.array([gr[d - 1, :depth] for d in row_depth]).reshape(len(row_depth), depth)
    return CondensedQP(np.array(H)[:depth, :depth], np.array(g)[:depth], rows, np.array(off), np.array(cost),
                       ctrl.a_min, ctrl.a_max)


def _slack_matrices(qp: CondensedQP) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                              np.ndarray]:
    """P, c, G, h (G x <= h: the hinge rows), and the variable bounds of the slack form."""
    n, nh = qp.n, qp.nh
    P = np.zeros((n + nh, n + nh))
    P[:n, :n] = qp.H
    c = np.concatenate([qp.g, qp.weight])
    G = np.hstack([qp.rows, -np.eye(nh)])  # h_d U - t_j <= -off_j
    h = -qp.offset
    lb = np.concatenate([np.full(n, qp.a_min), np.zeros(nh)])
    ub = np.concatenate([np.full(n, qp.a_max), np.full(nh, np.inf)])
    return P, c, G, h, lb, ub


def solve_piqp(qp: CondensedQP) -> tuple[str, np.ndarray, float, int]:
    import piqp

    P, c, G, h, lb, ub = _slack_matrices(qp)
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = 1e-10
    solver.settings.eps_rel = 1e-10
    solver.settings.verbose = False
    solver.setup(np.asfortranarray(P), c, None, None, np.asfortranarray(G), None, h, lb, ub)  # h_l <= G x <= h_u
    status = solver.solve()
    info = solver.result.info
    ok = status == piqp.PIQP_SOLVED
    return ("ok" if ok else str(status)), np.array(solver.result.x[:qp.n]), info.run_time * 1e6, int(info.iter)


def solve_proxsuite(qp: CondensedQP) -> tuple[str, np.ndarray, float, int]:
    import proxsuite

    P, c, G, h, lb, ub = _slack_matrices(qp)
    nv = qp.n + qp.nh
    # ProxQP dense takes l <= C x <= u; the variable bounds go in as identity rows (its box option differs by
    # version), the hinge rows with no lower bound
    C = np.vstack([G, np.eye(nv)])
    lo = np.concatenate([np.full(qp.nh, -1e20), lb])
    hi = np.concatenate([h, np.where(np.isfinite(ub), ub, 1e20)])
    solver = proxsuite.proxqp.dense.QP(nv, 0, C.shape[0])
    solver.settings.eps_abs = 1e-10
    solver.settings.eps_rel = 0.0
    solver.settings.verbose = False
    solver.init(P, c, None, None, C, lo, hi)
    solver.solve()
    info = solver.results.info
    ok = info.status == proxsuite.proxqp.PROXQP_SOLVED
    return ("ok" if ok else str(info.status)), np.array(solver.results.x[:qp.n]), float(info.run_time), int(info.iter)


@dataclass
class CompiledPeerRun:
    """Every solver of the group over one set of states at one tree size."""

    nodes: int
    times_us: dict[str, list[float]] = field(default_factory=dict)
    iterations: dict[str, list[int]] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)
    u0_errors: dict[str, list[float]] = field(default_factory=dict)
    objective_gaps: dict[str, list[float]] = field(default_factory=dict)  # relative, peer - ours
    unavailable: dict[str, str] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"nodes": self.nodes}
        ours = _median(self.times_us.get("ours", []))
        for name, times in self.times_us.items():
            med = _median(times)
            errs = self.u0_errors.get(name, [])
            gaps = self.objective_gaps.get(name, [])
            out[name] = {
                "timed": TIMED[name],
                "qp_median_us": med,
                "qp_p99_us": _percentile(times, 99),
                "iterations_median": _median([float(i) for i in self.iterations[name]]),
                "failures": self.failures[name],
                "ratio_to_ours": med / ours if ours > 0 else None,
                "max_u0_difference": max(errs) if errs else 0.0,
                "max_objective_gap": max(gaps) if gaps else 0.0,
            }
        for name, why in self.unavailable.items():
            out[name] = {"unavailable": why}
        return out


def _median(values: Sequence[float]) -> float:
    return float(np.median(values)) if len(values) else math.nan


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def run_compiled_peers(ctrl: Controller, states: Sequence[ControllerInput], names: Sequence[str] = COMPILED_PEERS,
                       repeat: int = 3, progress: Callable[[], None] | None = None) -> CompiledPeerRun:
    """Our QP phase and every peer in ``names`` on the QP of each state's step, ``repeat`` times each."""
    run = CompiledPeerRun(ctrl.n_max)
    if ctrl.config.weights.risk != "hinge":
        # the exported QP is the hinge's; the CVaR form has eta in every row (the backup solves it, in the step)
        run.unavailable = {name: f"risk {ctrl.config.weights.risk}: only the hinge QP is exported" for name in names}
        return run
    solvers: dict[str, Callable[[CondensedQP], tuple[str, np.ndarray, float, int]]] = {}
    for name in names:
        if name == "daqp":
            continue
        try:
            __import__(name)
        except ImportError as exc:
            run.unavailable[name] = f"not installed ({exc}); pip install {name}"
            continue
        solvers[name] = {"piqp": solve_piqp, "proxsuite": solve_proxsuite}[name]
    active = ["ours", *(n for n in names if n == "daqp"), *solvers]
    for name in active:
        run.times_us[name], run.iterations[name], run.u0_errors[name], run.objective_gaps[name] = [], [], [], []
        run.failures[name] = 0
    for s in states:
        for _ in range(max(1, repeat)):
            r = ctrl.step(s)
            run.times_us["ours"].append(r.solve_us)
        run.iterations["ours"].append(r.iterations)
        run.failures["ours"] += 0 if r.ok else 1
        if r.depth == 0:
            continue
        qp = condensed_qp(ctrl, r.depth)
        U_ours = np.array(r.U[:r.depth])
        J_ours = qp.objective(U_ours)
        results: dict[str, tuple[str, np.ndarray, float, int]] = {}
        if "daqp" in active:
            for _ in range(max(1, repeat)):
                status, iters, us, U = ctrl.solve_backup()
                run.times_us["daqp"].append(us)
            results["daqp"] = (status, np.array(U), us, iters)
        for name, solve in solvers.items():
            for _ in range(max(1, repeat)):
                t0 = time.perf_counter()
                res = solve(qp)
                if not math.isfinite(res[2]) or res[2] <= 0:  # no own clock: the call's wall time
                    res = (res[0], res[1], (time.perf_counter() - t0) * 1e6, res[3])
                run.times_us[name].append(res[2])
            results[name] = res
        for name, (status, U, _, iters) in results.items():
            run.iterations[name].append(iters)
            if status != "ok":
                run.failures[name] += 1
                continue
            U = np.clip(U, qp.a_min, qp.a_max)
            run.u0_errors[name].append(abs(float(U[0]) - float(U_ours[0])))
            run.objective_gaps[name].append((qp.objective(U) - J_ours) / max(1.0, abs(J_ours)))
        if progress is not None:
            progress()
    return run
