"""The controller's model, written once as CasADi expressions and generated to C (``<prefix>_model.c``).

* **Leader models.** Each kind of ``sdhl_runtime.config.MODELS`` is one function in :data:`LEADER_MEANS`: the mean
  of the leader's next acceleration from its state ``(v, s, a, v_HV)`` (speed, radar gap, acceleration, speed of
  the vehicle ahead) and the parameters ``p`` (``sdhl_runtime.solver.DRIVER_PARAMS`` order). The spread
  ``sigma0 sqrt(v dt)`` (no diffusion at standstill) is common to all, or ``driver.spread: flat``'s
  ``sigma0 sqrt(dt)`` ramped below 1 m/s. Which parameter values are valid is the
  schema ``sdhl_runtime.config.DRIVER_SCHEMA``; the step's check is generated from it.
* **Prediction model (Definition 1, eq. 6-9).** The state ``x = [h_L* - h_L, v_L - v, h_P* - h_P, v_P - v, a]``
  from the measurements, its continuous-time dynamics with the first-order actuator lag, and the Euler
  discretisation; ``A``, ``B``, ``C`` are the Jacobians of that discrete map, and the free response the tree
  propagates and the input response the condensed cost uses (``casadi_qp``) are both built from them.

The step's hand-written C keeps only the generic algorithms (best-first tree, Gaussian branching, aggregation, the
QP iteration). ``codegen/model.py`` and ``sdhl_runtime/driver_model.py`` stay independent numpy references: tests
compare them with what is generated here. Adding a leader model: one entry in :data:`LEADER_MEANS`, its name in
``MODELS``, the parameters it reads in the schema (and, for the numpy reference, ``branch_moments``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdhl_runtime.config import DRIVER_SCHEMA, SdhlConfig
from sdhl_runtime.driver_model import SPREAD_RAMP_V
from sdhl_runtime.solver import DRIVER_PARAMS

# The leader state a model reads, in the order of the generated function's second argument.
LEADER_STATE = ("v", "s", "a", "v_hv")
# Definition 1's state, its input and its disturbance.
STATE = ("gap_err_leader", "dv_leader", "gap_err_pred", "dv_pred", "accel")
DISTURBANCE = ("a_leader", "a_pred")
# The measurements the initial state is made of, in the order of the generated function's argument.
MEASUREMENTS = ("follower", "v", "a", "v_leader", "gap_leader", "v_pred", "gap_pred")


@dataclass(frozen=True)
class Env:
    """What a leader model may use besides its parameters and state: the step and the acceleration bounds."""

    dt: float
    a_min: float
    a_max: float
    spread: str = "sqrt_v"  # sdhl_runtime.config.SPREADS


def _p(p: Any) -> dict[str, Any]:
    return {name: p[i] for i, name in enumerate(DRIVER_PARAMS)}


def _x(x: Any) -> dict[str, Any]:
    return {name: x[i] for i, name in enumerate(LEADER_STATE)}


def _ovm(p: dict[str, Any], s: Any) -> Any:
    import casadi as ca

    return p["v0"] / 2.0 * (ca.tanh(s / p["s_c"] - p["alpha"]) + ca.tanh(p["alpha"]))


def paper_mean(p: dict[str, Any], x: dict[str, Any], env: Env) -> Any:
    """The paper's stochastic OVM (eq. 11-12): ``beta (v_op(s) - v)``."""
    return p["beta"] * (_ovm(p, x["s"]) - x["v"])


def fvdm_mean(p: dict[str, Any], x: dict[str, Any], env: Env) -> Any:
    """Full velocity difference model: the OVM plus ``lam (v_HV - v)``, inside the acceleration bounds."""
    import casadi as ca

    return ca.fmin(ca.fmax(paper_mean(p, x, env) + p["lam"] * (x["v_hv"] - x["v"]), env.a_min), env.a_max)


def ou_fvdm_mean(p: dict[str, Any], x: dict[str, Any], env: Env) -> Any:
    """Acceleration persistence: ``a`` relaxes towards the FVDM target with time constant ``tau_r`` (AR(1))."""
    return x["a"] + env.dt / p["tau_r"] * (fvdm_mean(p, x, env) - x["a"])


LEADER_MEANS: dict[str, Callable[[dict[str, Any], dict[str, Any], Env], Any]] = {
    "paper": paper_mean, "fvdm": fvdm_mean, "ou_fvdm": ou_fvdm_mean}


def leader_spread(p: dict[str, Any], x: dict[str, Any], env: Env) -> Any:
    """Standard deviation of the next acceleration: ``sigma0 sqrt(v dt)``, v clipped at 0; with the "flat"
    spread ``sigma0 sqrt(dt) min(v / SPREAD_RAMP_V, 1)`` (``sdhl_runtime.driver_model.spread_factor``)."""
    import casadi as ca

    if env.spread == "sqrt_v":
        return p["sigma0"] * ca.sqrt(ca.fmax(x["v"], 0.0) * env.dt)
    return p["sigma0"] * math.sqrt(env.dt) * ca.fmin(ca.fmax(x["v"], 0.0) / SPREAD_RAMP_V, 1.0)


def _env(config: SdhlConfig) -> Env:
    v = config.vehicle
    return Env(dt=v.dt, a_min=v.a_min, a_max=v.a_max, spread=config.driver.spread)


def leader_moments(config: SdhlConfig, name: str = "leader_moments") -> Any:
    """``name(p[7], x[4]) -> (mean, sd)`` of the configured leader model."""
    import casadi as ca

    p, x = ca.SX.sym("p", len(DRIVER_PARAMS)), ca.SX.sym("x", len(LEADER_STATE))
    env = _env(config)
    mean = LEADER_MEANS[config.driver.model](_p(p), _x(x), env)
    return ca.Function(name, [p, x], [mean, leader_spread(_p(p), _x(x), env)], ["p", "x"], ["mean", "sd"])


@dataclass(frozen=True)
class LeaderStages:
    """:func:`leader_moments` split by how often its parts change, so that the tree computes each part once:

    * ``prepare(p) -> q``: the subexpressions of the parameters alone (``tanh(alpha)``, ``v0 / 2``, ...), once
      per step;
    * ``gap(p, q, s) -> g``: those of the parameters and the radar gap alone (the optimal velocity), once per
      sibling group, whose members share the radar gap;
    * ``node(p, q, g, x) -> (mean, sd)``: the rest, once per node.

    The split is CasADi's ``extract_parametric`` on the model's own expression graph: the operations, and so the
    rounding, are those of the unsplit function. ``n_q``/``n_g`` are at least 1 (C arrays)."""

    prepare: Any
    gap: Any
    node: Any
    n_q: int
    n_g: int


def leader_stages(config: SdhlConfig, prefix: str) -> LeaderStages:
    import casadi as ca

    full = leader_moments(config)
    p, x = ca.SX.sym("p", len(DRIVER_PARAMS)), ca.SX.sym("x", len(LEADER_STATE))
    out = ca.vertcat(*full(p, x))
    after_p, q_syms, q_exprs = ca.extract_parametric(out, p)
    q, q_expr = ca.vertcat(*q_syms), ca.vertcat(*q_exprs)
    s = x[LEADER_STATE.index("s")]
    node_out, g_syms, g_exprs = ca.extract_parametric(after_p, ca.vertcat(p, q, s))
    g, g_expr = ca.vertcat(*g_syms), ca.vertcat(*g_exprs)
    n_q, n_g = q.numel(), g.numel()
    # empty stages still take a (padded) argument: the C calls every stage the same way for every model
    q_in = q if n_q else ca.SX.sym("q", 1)
    g_in = g if n_g else ca.SX.sym("g", 1)
    q_out = q_expr if n_q else ca.SX(1, 1)
    g_out = g_expr if n_g else ca.SX(1, 1)
    return LeaderStages(
        prepare=ca.Function(f"{prefix}_driver_prepare", [p], [q_out], ["p"], ["q"]),
        gap=ca.Function(f"{prefix}_leader_gap", [p, q_in, s], [g_out], ["p", "q", "s"], ["g"]),
        node=ca.Function(f"{prefix}_leader_node", [p, q_in, g_in, x], [node_out[0], node_out[1]],
                         ["p", "q", "g", "x"], ["mean", "sd"]),
        n_q=max(n_q, 1), n_g=max(n_g, 1))


def driver_valid(name: str = "driver_valid") -> Any:
    """``name(p[7]) -> 1 or 0``: whether the parameters lie in the schema's region (finiteness is the caller's)."""
    import casadi as ca

    p = ca.SX.sym("p", len(DRIVER_PARAMS))
    ok = ca.SX(1.0)
    for i, (param, region) in enumerate(DRIVER_SCHEMA):  # DRIVER_PARAMS is this table's order
        if region == "positive":
            ok = ca.logic_and(ok, p[i] > 0.0)
        elif region == "non_negative":
            ok = ca.logic_and(ok, p[i] >= 0.0)
        elif region != "finite":
            raise ValueError(f"unknown region {region!r} of {param!r} in DRIVER_SCHEMA")
    return ca.Function(name, [p], [ok], ["p"], ["ok"])


def initial_state(config: SdhlConfig, name: str = "initial_state") -> Any:
    """``name(meas[7]) -> x0[5]``: Definition 1's state from the measurements (``MEASUREMENTS`` order)."""
    import casadi as ca

    veh = config.vehicle
    m = ca.SX.sym("m", len(MEASUREMENTS))
    k, v, a, v_l, gap_l, v_p, gap_p = (m[i] for i in range(len(MEASUREMENTS)))
    desired_leader_gap = k * veh.desired_gap + (k - 1) * veh.vehicle_length  # follower k is k cars behind
    x0 = ca.vertcat(desired_leader_gap - gap_l, v_l - v, veh.desired_gap - gap_p, v_p - v, a)
    return ca.Function(name, [m], [x0], ["meas"], ["x0"])


def dynamics(config: SdhlConfig) -> Any:
    """``f(x, u, w) -> x_next``: the Euler discretisation of Definition 1 with the actuator lag ``tau_a``."""
    import casadi as ca

    dt, tau = config.vehicle.dt, config.vehicle.tau_a
    x, u, w = ca.SX.sym("x", len(STATE)), ca.SX.sym("u"), ca.SX.sym("w", len(DISTURBANCE))
    xdot = ca.vertcat(
        -x[1],  # d/dt (h_L* - h_L) = -(v_L - v)
        w[0] - x[4],  # d/dt (v_L - v) = a_L - a
        -x[3],
        w[1] - x[4],
        (u - x[4]) / tau,  # the actuator reaches the command u with lag tau
    )
    return ca.Function("dynamics", [x, u, w], [x + dt * xdot], ["x", "u", "w"], ["x_next"])


@dataclass(frozen=True)
class Discrete:
    """The linear discrete model ``x+ = A x + B u + C w`` (the Jacobians of :func:`dynamics`)."""

    A: np.ndarray  # (5, 5)
    B: np.ndarray  # (5,)
    C: np.ndarray  # (5, 2)


def discrete(config: SdhlConfig) -> Discrete:
    import casadi as ca

    f = dynamics(config)
    x, u, w = ca.SX.sym("x", len(STATE)), ca.SX.sym("u"), ca.SX.sym("w", len(DISTURBANCE))
    xn = f(x, u, w)
    jac = ca.Function("jacobians", [x, u, w], [ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, w)])
    A, B, C = (np.array(ca.DM(m)) for m in jac(np.zeros(len(STATE)), 0.0, np.zeros(len(DISTURBANCE))))
    residual = ca.Function("affine", [x, u, w], [xn - ca.mtimes(A, x) - ca.mtimes(B, u) - ca.mtimes(C, w)])
    probe = residual(np.arange(1.0, 6.0), 0.7, np.array([0.3, -0.2]))
    if float(ca.norm_inf(probe)) > 1e-12:
        raise ValueError("the prediction model is not linear: the condensed QP needs x+ = A x + B u + C w")
    return Discrete(A=A, B=B.ravel(), C=C)


def free_step(config: SdhlConfig, name: str = "free_step") -> Any:
    """``name(x[5], w[2]) -> x_next[5]`` with ``u = 0``: the free response of a tree node from its parent's."""
    import casadi as ca

    m = discrete(config)
    x, w = ca.SX.sym("x", len(STATE)), ca.SX.sym("w", len(DISTURBANCE))
    return ca.Function(name, [x, w], [ca.mtimes(ca.DM(m.A), x) + ca.mtimes(ca.DM(m.C), w)], ["x", "w"],
                       ["x_next"])


def input_response(config: SdhlConfig) -> np.ndarray:
    """``Gamma[d-1]`` (5 x N) = d x_d / d U for d = 1..N: powers of this model's ``A`` times its ``B``."""
    from .model import input_response as powers

    m = discrete(config)
    return powers(m.A, m.B, config.tree.horizon)


def generate_model_c(config: SdhlConfig, prefix: str) -> tuple[str, str, LeaderStages]:
    """C source and header of the model functions of ``prefix``'s solver (CasADi's calling convention; none needs
    work arrays), and the leader model's stages (their sizes go into the workspace). ``<prefix>_leader_moments``
    is the unsplit model, for callers outside the tree (tests, tools)."""
    import casadi as ca

    stages = leader_stages(config, prefix)
    functions = [leader_moments(config, f"{prefix}_leader_moments"), stages.prepare, stages.gap, stages.node,
                 driver_valid(f"{prefix}_driver_valid"), initial_state(config, f"{prefix}_initial_state"),
                 free_step(config, f"{prefix}_free_step")]
    name = f"{prefix}_model"
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False, "casadi_int": "int", "casadi_real": "double"})
    for f in functions:
        cg.add(f)
    source = cg.dump()
    # scalar SX functions keep their intermediates in locals; the step passes no work arrays
    if any("w[" in line for line in source.splitlines() if not line.lstrip().startswith("/*")):
        raise ValueError(f"{name}.c uses work arrays; the step calls the model functions without them")
    guard = f"{name.upper()}_H"
    decls = "\n".join(f"int {f.name()}(const double** arg, double** res, casadi_int* iw, double* w, int mem);"
                      for f in functions)
    header = (f"/* AUTOGENERATED by codegen: the model functions of {prefix} (codegen/symbolic.py) */\n"
              f"#ifndef {guard}\n#define {guard}\n#ifndef casadi_int\n#define casadi_int int\n#endif\n"
              f"{decls}\n#endif\n")
    return source, header, stages
