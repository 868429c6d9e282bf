"""Independent numpy reference of the SDHL step: scenario tree, eq. 16 node by node, and a QP solved by Clarabel.

It is written from the paper, not from the C: the tree keeps every node's own state, the cost is summed node by
node (no per-depth aggregation), the hinge gets one slack per node (eq. 26-29) including the nodes whose gap
error does not depend on the inputs, and the QP goes to Clarabel, an interior-point solver of different
lineage. Tests compare the compiled step against it; ``sdhl profile`` uses it for the peer solvers.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.driver_model import branch_distribution, hv_speeds
from sdhl_runtime.state import ControllerInput

from .model import GAP_ERR_PRED, LinearModel

PROB_FLOOR = 1e-12  # same rule as the C: branches below this realisation probability are not added


@dataclass
class ReferenceTree:
    parent: list[int] = field(default_factory=list)
    depth: list[int] = field(default_factory=list)
    prob: list[float] = field(default_factory=list)
    p_branch: list[float] = field(default_factory=list)
    a_leader: list[float] = field(default_factory=list)
    a_pred: list[float] = field(default_factory=list)
    v_leader: list[float] = field(default_factory=list)
    radar_gap: list[float] = field(default_factory=list)
    # per added node: the m interval probabilities of its children (empty at depth N)
    child_probs: list[list[float]] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.parent)

    @property
    def max_depth(self) -> int:
        return max(self.depth)

    def children(self, i: int) -> list[int]:
        return [j for j, p in enumerate(self.parent) if p == i]


def initial_state(config: SdhlConfig, s: ControllerInput) -> np.ndarray:
    """Definition 1: x0 = [h_L* - h_L, v_L - v, h_P* - h_P, v_P - v, a]."""
    veh = config.vehicle
    return np.array([
        veh.desired_leader_gap(s.follower_index) - s.gap_to_leader,
        s.v_leader - s.v,
        veh.desired_gap - s.gap_pred,
        s.v_pred - s.v,
        s.a,
    ])


def predecessor_accel(s: ControllerInput, depth: int, a_leader: float) -> float:
    if s.follower_index == 1:
        return a_leader
    if s.pred_plan:
        return s.pred_plan[min(depth - 1, len(s.pred_plan) - 1)]
    return s.a_pred


def build_tree(config: SdhlConfig, s: ControllerInput) -> ReferenceTree:
    veh, N = config.vehicle, config.tree.horizon
    # the background HV's predicted speed at each depth (held when driver.tau_hv is 0)
    v_hv = hv_speeds(s.v_leader + s.leader_range_rate, s.hv_accel, config.driver.tau_hv, veh.dt, N)
    t = ReferenceTree()
    t.parent.append(-1)
    t.depth.append(0)
    t.prob.append(1.0)
    t.p_branch.append(1.0)
    t.a_leader.append(s.a_leader)
    t.a_pred.append(s.a_leader if s.follower_index == 1 else s.a_pred)
    t.v_leader.append(s.v_leader)
    t.radar_gap.append(s.leader_radar_gap)

    def add(parent: int, p_branch: float, prob: float, a_l: float, a_p: float) -> int:
        t.parent.append(parent)
        t.depth.append(t.depth[parent] + 1)
        t.prob.append(prob)
        t.p_branch.append(p_branch)
        t.a_leader.append(a_l)
        t.a_pred.append(a_p)
        t.radar_gap.append(t.radar_gap[parent] + veh.dt * (v_hv[t.depth[parent]] - t.v_leader[parent]))
        t.v_leader.append(max(t.v_leader[parent] + veh.dt * a_l, 0.0))
        return t.n - 1

    if config.controller == "baseline":
        while t.n < config.n_nodes and t.depth[-1] < N:
            add(t.n - 1, 1.0, 1.0, s.a_leader, t.a_pred[0])
        t.child_probs = [[1.0]] * (t.n - 1) + [[]]
        return t

    heap: list[tuple[float, int, int, float, float]] = []  # (-prob, creation order, parent, p, a)
    seq = 0

    def push_children(node: int) -> None:
        nonlocal seq
        if t.depth[node] >= N:
            t.child_probs.append([])
            return
        probs, values = branch_distribution(config.driver, t.v_leader[node], t.radar_gap[node], veh.dt,
                                            veh.a_min, veh.a_max, t.a_leader[node],
                                            v_hv[t.depth[node]] - t.v_leader[node])
        t.child_probs.append(probs)
        for p, a in zip(probs, values):
            pi = t.prob[node] * p
            if pi >= PROB_FLOOR:
                heapq.heappush(heap, (-pi, seq, node, p, a))
                seq += 1

    # quadrature branching keeps the nodes the full horizon needs: best-first growth stops once the budget left is
    # what extends the deepest level to depth N, and that is spent on the chain of most probable children from the
    # most probable deepest node (without it, 3-point trees stop at depth 9 of 10 at 50 nodes)
    reserve = config.driver.branching == "gauss_hermite"
    push_children(0)
    while t.n < config.n_nodes and heap:
        if reserve and config.n_nodes - t.n <= N - t.max_depth:
            break
        neg_pi, _, parent, p, a = heapq.heappop(heap)
        d = t.depth[parent] + 1
        node = add(parent, p, -neg_pi, a, predecessor_accel(s, d, a))
        push_children(node)
    if reserve:
        deepest = [i for i in range(t.n) if t.depth[i] == t.max_depth]
        node = max(deepest, key=lambda i: (t.prob[i], -i))
        while t.n < config.n_nodes and t.depth[node] < N:
            probs, values = branch_distribution(config.driver, t.v_leader[node], t.radar_gap[node], veh.dt,
                                                veh.a_min, veh.a_max, t.a_leader[node],
                                                v_hv[t.depth[node]] - t.v_leader[node])
            k = max(range(len(probs)), key=lambda i: (probs[i], -i))
            if not t.prob[node] * probs[k] >= PROB_FLOOR:
                break
            node = add(node, probs[k], t.prob[node] * probs[k], values[k],
                       predecessor_accel(s, t.depth[node] + 1, values[k]))
            push_children(node)
    return t


@dataclass
class NodeQP:
    """Eq. 16 written node by node: x_i = f_i + G_i U for every non-root node i."""

    tree: ReferenceTree
    free: np.ndarray  # (n, 5) free responses, row 0 = x0
    G: np.ndarray  # (n, 5, N) input responses, G[0] = 0
    n_inputs: int  # inputs that some node depends on (= tree depth)
    config: SdhlConfig
    bounds: tuple[float, float] = (-np.inf, np.inf)  # the command bounds at the state's ego speed

    def states(self, U: np.ndarray) -> np.ndarray:
        """Simulate every node along the tree with inputs U (independent of ``free``/``G``)."""
        model = LinearModel.from_config(self.config)
        t = self.tree
        X = np.zeros((t.n, 5))
        X[0] = self.free[0]
        for i in range(1, t.n):
            p = t.parent[i]
            X[i] = model.A @ X[p] + model.B * U[t.depth[p]] + model.C @ np.array([t.a_leader[i], t.a_pred[i]])
        return X

    def weights(self) -> np.ndarray:
        """Each node's weight in the cost: its probability pi (eq. 16), or with ``weights.node_weight`` "per_depth"
        pi divided by the summed probability of the nodes at its depth, raised to ``weights.depth_power``."""
        pi = np.array(self.tree.prob, dtype=float)
        if self.config.weights.node_weight == "probability":
            return pi
        depth = np.array(self.tree.depth)
        g = self.config.weights.depth_power
        mass = {d: pi[depth == d].sum() ** g for d in set(self.tree.depth)}
        return np.array([p / mass[d] for p, d in zip(pi, depth)])

    def objective(self, U: np.ndarray) -> float:
        """Eq. 16 at U: sum pi x'Qx over non-root nodes + sum pi R u^2 over non-leaf nodes + M sum pi hinge."""
        cfg, t = self.config, self.tree
        w = self.weights()
        U = np.concatenate([np.asarray(U, float), np.zeros(cfg.tree.horizon - len(U))])
        X = self.states(U)
        Q = np.diag(cfg.weights.Q)
        has_child = np.zeros(t.n, bool)
        for p in t.parent[1:]:
            has_child[p] = True
        J = 0.0
        cvar = cfg.weights.risk == "cvar"
        for i in range(t.n):
            if i > 0:
                J += w[i] * X[i] @ Q @ X[i]
                if not cvar:
                    J += cfg.hinge_weight * w[i] * max(X[i, GAP_ERR_PRED] - cfg.weights.e, 0.0)
            if has_child[i]:
                J += w[i] * cfg.weights.R * U[t.depth[i]] ** 2
        if cvar and cfg.hinge_weight > 0:
            pi = w[1:]
            J += cfg.hinge_weight * pi.sum() * cvar_of(X[1:, GAP_ERR_PRED] - cfg.weights.e, pi / pi.sum(),
                                                       cfg.weights.cvar_alpha)
        return float(J)

    def quadratic(self) -> tuple[np.ndarray, np.ndarray, float]:
        """H, g, const of the quadratic part (1/2 U'HU + g'U + const) on all N inputs, node by node."""
        cfg, t = self.config, self.tree
        N = cfg.tree.horizon
        Q = np.diag(cfg.weights.Q)
        H = np.zeros((N, N))
        g = np.zeros(N)
        const = 0.0
        w = self.weights()
        for i in range(1, t.n):
            Gi, fi, pi = self.G[i], self.free[i], w[i]
            H += 2.0 * pi * Gi.T @ Q @ Gi
            g += 2.0 * pi * Gi.T @ Q @ fi
            const += pi * fi @ Q @ fi
        for i in range(t.n):
            if i in t.parent:
                H[t.depth[i], t.depth[i]] += 2.0 * w[i] * cfg.weights.R
        return H, g, float(const)


def cvar_of(loss: np.ndarray, q: np.ndarray, alpha: float) -> float:
    """CVaR_alpha of a discrete loss with probabilities q (sum 1): the mean of the worst (1 - alpha) tail, with
    the atom at the alpha-quantile split; written from the definition (sorting), not from the R-U minimisation."""
    order = np.argsort(loss)[::-1]
    tail, acc = 1.0 - alpha, 0.0
    total = 0.0
    for i in order:
        take = min(q[i], tail - acc)
        if take <= 0.0:
            break
        total += take * loss[i]
        acc += take
    return float(total / tail)


def node_qp(config: SdhlConfig, s: ControllerInput, tree: ReferenceTree | None = None) -> NodeQP:
    tree = tree or build_tree(config, s)
    model = LinearModel.from_config(config)
    N = config.tree.horizon
    free = np.zeros((tree.n, 5))
    G = np.zeros((tree.n, 5, N))
    free[0] = initial_state(config, s)
    for i in range(1, tree.n):
        p = tree.parent[i]
        free[i] = model.A @ free[p] + model.C @ np.array([tree.a_leader[i], tree.a_pred[i]])
        G[i] = model.A @ G[p]
        G[i][:, tree.depth[p]] += model.B
    return NodeQP(tree, free, G, tree.max_depth, config, config.vehicle.command_bounds(s.v))


@dataclass
class ReferenceSolution:
    U: np.ndarray  # (N,), unused inputs held at the last used one (as the C does)
    objective: float
    status: str


def solve_reference(qp: NodeQP, tol: float = 1e-11) -> ReferenceSolution:
    """Solve the slack form (eq. 26-29) with Clarabel: variables [U_0..U_{D-1}, t_1..t_{n-1}]."""
    import clarabel
    import scipy.sparse as sp

    cfg, t = qp.config, qp.tree
    D = qp.n_inputs
    H, g, const = qp.quadratic()
    H, g = H[:D, :D], g[:D]
    nodes = list(range(1, t.n)) if cfg.hinge_weight > 0 else []
    m = len(nodes)
    # CVaR (Rockafellar-Uryasev): one more variable eta after the inputs, cost M P eta, and every node's slack
    # t_i >= loss_i - eta with weight M pi_i / (1 - alpha)
    ne = 1 if (cfg.weights.risk == "cvar" and m) else 0
    nv = D + ne + m
    P = np.zeros((nv, nv))
    P[:D, :D] = H
    scale = 1.0 / (1.0 - cfg.weights.cvar_alpha) if ne else 1.0
    w = qp.weights()
    q = np.concatenate([g, [cfg.hinge_weight * sum(w[i] for i in nodes)] * ne,
                        [cfg.hinge_weight * w[i] * scale for i in nodes]])
    rows, rhs = [], []
    # t_i >= G_i[gap] U + f_i[gap] - e (- eta)  ->  G_i[gap] U (- eta) - t_i <= e - f_i[gap]
    for j, i in enumerate(nodes):
        r = np.zeros(nv)
        r[:D] = qp.G[i][GAP_ERR_PRED, :D]
        if ne:
            r[D] = -1.0
        r[D + ne + j] = -1.0
        rows.append(r)
        rhs.append(cfg.weights.e - qp.free[i][GAP_ERR_PRED])
    for j in range(m):  # -t <= 0
        r = np.zeros(nv)
        r[D + ne + j] = -1.0
        rows.append(r)
        rhs.append(0.0)
    for k in range(D):  # a_min <= U_k <= a_max
        r = np.zeros(nv)
        r[k] = 1.0
        rows.append(r)
        rhs.append(qp.bounds[1])
        rows.append(-r)
        rhs.append(-qp.bounds[0])
    A = sp.csc_matrix(np.array(rows))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = tol
    settings.tol_gap_rel = tol
    settings.tol_feas = tol
    settings.tol_ktratio = 1e-9
    settings.max_iter = 200
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), q, A, np.array(rhs),
                                    [clarabel.NonnegativeConeT(len(rhs))], settings)
    sol = solver.solve()
    U = np.array(sol.x[:D])
    U_full = np.concatenate([U, np.full(cfg.tree.horizon - D, U[-1])])
    return ReferenceSolution(U_full, qp.objective(U_full), str(sol.status))
