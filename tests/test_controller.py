"""The compiled step against the independent numpy/Clarabel reference, the tree rules, bounds and fallbacks."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codegen.model import GAP_ERR_PRED
from codegen.reference import PROB_FLOOR, build_tree, node_qp, solve_reference
from sdhl_runtime.config import SdhlConfig, TreeSpec, Vehicle, load_driver_params, spec_hash
from sdhl_runtime.driver_model import branch_distribution, discretise
from sdhl_runtime.state import ControllerInput

from _solvers import ROOT, controller

SDHL = SdhlConfig()
BASELINE = SdhlConfig(controller="baseline")


def random_state(rng: np.random.Generator) -> ControllerInput:
    """Wide but physical states: small and large gaps, closing and opening, braking leaders, plans."""
    k = int(rng.integers(1, 4))
    v = float(rng.uniform(2.0, 30.0))
    v_l = max(0.0, v + float(rng.uniform(-5.0, 5.0)))
    gap_p = float(rng.uniform(3.0, 30.0))
    a_l = float(rng.uniform(-5.0, 2.5))
    s = float(rng.uniform(3.0, 60.0))
    rr = float(rng.uniform(-6.0, 6.0))
    if k == 1:
        return ControllerInput(1, v, float(rng.uniform(-3, 2)), v_l, a_l, gap_p, s, rr, v_l, a_l, gap_p)
    gap_l = SDHL.vehicle.desired_leader_gap(k) + float(rng.uniform(-12.0, 12.0))
    plan = tuple(float(x) for x in rng.uniform(-4.0, 2.0, size=int(rng.integers(0, 6))))
    return ControllerInput(k, v, float(rng.uniform(-3, 2)), v_l, a_l, gap_l, s, rr,
                           max(0.0, v + float(rng.uniform(-5, 5))), float(rng.uniform(-4, 2)), gap_p, plan)


STATES = [random_state(np.random.default_rng(seed)) for seed in range(240)]


@pytest.fixture(scope="module")
def sdhl():
    return controller(SDHL)


@pytest.fixture(scope="module")
def baseline():
    return controller(BASELINE)


def test_tree_matches_reference(sdhl):
    for s in STATES:
        sdhl.step(s)
        tree = sdhl.tree()
        ref = build_tree(SDHL, s)
        assert tree["parent"] == ref.parent
        assert tree["depth"] == ref.depth
        for name in ("prob", "p_branch", "a_leader", "a_pred", "v_leader", "radar_gap"):
            np.testing.assert_allclose(tree[name], getattr(ref, name), rtol=1e-12, atol=1e-12, err_msg=name)


def test_tree_is_best_first_and_within_horizon(sdhl):
    """No candidate left out has a larger realisation probability than any node that was added."""
    dt = SDHL.vehicle.dt
    N = SDHL.tree.horizon
    for s in STATES[:80]:
        sdhl.step(s)
        t = sdhl.tree()
        n = len(t["parent"])
        assert n <= SDHL.tree.n_max and max(t["depth"]) <= N
        added = {}
        for i in range(1, n):
            added.setdefault(t["parent"][i], []).append(t["p_branch"][i])
        smallest_added = min(t["prob"][1:])
        for i in range(n):
            if t["depth"][i] >= N:
                continue
            # the candidates of node i, recomputed with the compiled discretisation from the node's leader state
            mean_std = _moments(t["v_leader"][i], t["radar_gap"][i], dt)
            probs, _ = sdhl.discretise(*mean_std)
            taken = sorted(added.get(i, []))
            left = sorted(probs)
            for p in taken:
                left.remove(min(left, key=lambda q: abs(q - p)))
            for p in left:
                pi = t["prob"][i] * p
                if pi >= PROB_FLOOR and n == SDHL.tree.n_max:
                    assert pi <= smallest_added * (1 + 1e-12)
        assert all(t["prob"][i] <= t["prob"][t["parent"][i]] for i in range(1, n))


def _moments(v: float, s: float, dt: float) -> tuple[float, float]:
    from sdhl_runtime.driver_model import branch_moments

    return branch_moments(SDHL.driver, v, s, dt)


@given(mean=st.floats(-30, 30), std=st.floats(0, 5))
@settings(max_examples=300, deadline=None)
def test_discretisation_sums_to_one_and_matches_reference(mean, std):
    ctrl = controller(SDHL)
    p, a = ctrl.discretise(mean, std)
    p_ref, a_ref = discretise(mean, std, SDHL.vehicle.a_min, SDHL.vehicle.a_max, SDHL.driver.intervals)
    assert math.isclose(sum(p), 1.0, abs_tol=1e-12)
    assert all(x >= 0.0 for x in p)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a, a_ref, rtol=0, atol=1e-12)
    edges = np.linspace(SDHL.vehicle.a_min, SDHL.vehicle.a_max, SDHL.driver.intervals + 1)
    for i, value in enumerate(a):
        assert edges[i] - 1e-12 <= value <= edges[i + 1] + 1e-12


def test_discretisation_is_gaussian_mass():
    """Interior interval masses equal the Gaussian CDF differences (scipy as the independent reference)."""
    from scipy.stats import norm

    mean, std = 0.3, 0.7
    p, a = discretise(mean, std, -5.0, 3.0, 8)
    for i, (lo, hi) in enumerate(zip(np.linspace(-5, 3, 9)[:-1], np.linspace(-5, 3, 9)[1:])):
        lo_cdf = 0.0 if i == 0 else norm.cdf(lo, mean, std)
        hi_cdf = 1.0 if i == 7 else norm.cdf(hi, mean, std)
        assert p[i] == pytest.approx(hi_cdf - lo_cdf, abs=1e-14)
        if norm.cdf(hi, mean, std) - norm.cdf(lo, mean, std) > 1e-9:
            ref_mean = norm.expect(lambda x: x, loc=mean, scale=std, lb=lo, ub=hi, conditional=True)
            assert a[i] == pytest.approx(ref_mean, abs=1e-7)


def test_condensed_matrices_match_node_by_node_reference(sdhl):
    for s in STATES[:100]:
        r = sdhl.step(s)
        H, g, const_quad, const_hinge = sdhl.condensed()
        qp = node_qp(SDHL, s)
        H_ref, g_ref, c_ref = qp.quadratic()
        D = r.depth
        np.testing.assert_allclose(np.array(H)[:D, :D], H_ref[:D, :D], rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(g[:D], g_ref[:D], rtol=1e-11, atol=1e-9)
        assert const_quad == pytest.approx(c_ref, rel=1e-11, abs=1e-11)
        # the hinge constants are the nodes at depth 1-2, whose gap error cannot depend on U (actuator lag)
        hinge_const = sum(SDHL.weights.M * qp.tree.prob[i] * max(qp.free[i][GAP_ERR_PRED] - SDHL.weights.e, 0.0)
                          for i in range(1, qp.tree.n) if qp.tree.depth[i] <= 2)
        assert const_hinge == pytest.approx(hinge_const, rel=1e-11, abs=1e-11)


@pytest.mark.parametrize("config", [SDHL, BASELINE], ids=["sdhl", "baseline"])
def test_step_matches_clarabel_on_random_states(config):
    ctrl = controller(config)
    hinge_active = bounds_binding = 0
    for s in STATES:
        r = ctrl.step(s)
        assert r.ok, r.status
        qp = node_qp(config, s)
        ref = solve_reference(qp)
        assert ref.status in ("Solved", "AlmostSolved")
        assert abs(r.u0 - ref.U[0]) <= 1e-5, (s, r.u0, ref.U[0])
        assert r.objective == pytest.approx(ref.objective, rel=1e-7)
        # the objective the C reports is eq. 16 at its U, evaluated independently by simulating the tree
        assert r.objective == pytest.approx(qp.objective(np.array(r.U)), rel=1e-9)
        X = qp.states(np.array(r.U))
        hinge_active += int(config.hinge_weight > 0 and np.any(X[1:, GAP_ERR_PRED] > config.weights.e + 1e-6))
        bounds_binding += int(np.any(np.isclose(r.U[:r.depth], config.vehicle.a_min))
                              or np.any(np.isclose(r.U[:r.depth], config.vehicle.a_max)))
    assert bounds_binding >= 40
    if config.hinge_weight > 0:
        assert hinge_active >= 40


def _analytic_config(horizon: int) -> SdhlConfig:
    return SdhlConfig(controller="baseline", tree=TreeSpec(horizon=horizon, n_max=horizon + 1))


def test_baseline_equals_hand_checked_one_step_mpc():
    """N = 1: x1 = A x0 + B u + C w, J = x1'Q x1 + R u^2, so u* = -b q5 x1free[a] / (b^2 q5 + R), b = dt / tau."""
    config = _analytic_config(1)
    ctrl = controller(config)
    dt, tau = config.vehicle.dt, config.vehicle.tau_a
    b = dt / tau
    q = config.weights.Q
    R = config.weights.R
    # in equilibrium except for the ego's own acceleration a0: only the lag state is excited
    for a0 in (1.0, -2.0, 0.4):
        s = ControllerInput(1, 17.0, a0, 17.0, 0.0, 15.0, 19.4, 0.0, 17.0, 0.0, 15.0)
        r = ctrl.step(s)
        x1_free_a = (1.0 - b) * a0
        u_star = -b * q[4] * x1_free_a / (b * b * q[4] + R)
        assert r.u0 == pytest.approx(u_star, abs=1e-9)
        # objective: the two speed-difference states pick up -dt * a0 each step
        dv = -dt * a0
        J = q[1] * dv * dv + q[3] * dv * dv + q[4] * (x1_free_a + b * u_star) ** 2 + R * u_star**2
        assert r.objective == pytest.approx(J, rel=1e-9)
    # with a cheap input, the unconstrained optimum for a strongly negative a0 lies beyond a_max: the bound binds
    cheap = dataclasses.replace(config, weights=dataclasses.replace(config.weights, R=0.01))
    s = ControllerInput(1, 17.0, -15.0, 17.0, 0.0, 15.0, 19.4, 0.0, 17.0, 0.0, 15.0)
    u_free = -b * q[4] * (1.0 - b) * -15.0 / (b * b * q[4] + 0.01)
    assert u_free > config.vehicle.a_max
    assert controller(cheap).step(s).u0 == pytest.approx(config.vehicle.a_max, abs=1e-9)


def test_baseline_holds_measured_disturbances(baseline):
    s = STATES[5]
    baseline.step(s)
    t = baseline.tree()
    assert t["parent"] == list(range(-1, BASELINE.tree.horizon))
    assert all(p == 1.0 for p in t["prob"])
    assert all(a == s.a_leader for a in t["a_leader"][1:])
    expected_pred = s.a_leader if s.follower_index == 1 else s.a_pred
    assert all(a == expected_pred for a in t["a_pred"][1:])


def test_follower_two_uses_fresh_plan_then_holds_last(sdhl):
    plan = (-1.0, -2.0, -3.0)
    s = ControllerInput(2, 17.0, 0.0, 17.0, 0.0, 34.5, 19.4, 0.0, 17.0, 0.5, 15.0, plan)
    sdhl.step(s)
    t = sdhl.tree()
    for d, a in zip(t["depth"][1:], t["a_pred"][1:]):
        assert a == plan[min(d - 1, len(plan) - 1)]
    s_no_plan = ControllerInput(2, 17.0, 0.0, 17.0, 0.0, 34.5, 19.4, 0.0, 17.0, 0.5, 15.0)
    sdhl.step(s_no_plan)
    assert set(sdhl.tree()["a_pred"][1:]) == {0.5}


def test_input_vector_has_every_field_in_its_slot_and_the_result_is_immutable(sdhl):
    """write_input packs the measured head in one struct: read back slot by slot against the named indices; a
    shorter plan leaves the rest of the previous one in place (the step reads only n_plan). The result cannot be
    changed after the step (the node checks the command it got, not a copy)."""
    from sdhl_runtime import solver as S

    buf = (S.ctypes.c_double * (S.IN_PLAN + 10))()
    s = ControllerInput(2, 17.5, -0.25, 18.0, 0.5, 31.25, 29.5, 0.75, 16.5, -1.5, 14.25, (-1.0, -2.0, -3.0),
                        hv_accel=0.125)
    S.write_input(buf, s, 10)
    expected = {S.IN_FOLLOWER: 2, S.IN_V: 17.5, S.IN_A: -0.25, S.IN_VL: 18.0, S.IN_AL: 0.5, S.IN_GAP_L: 31.25,
                S.IN_RADAR_GAP: 29.5, S.IN_RANGE_RATE: 0.75, S.IN_A_HV: 0.125, S.IN_VP: 16.5, S.IN_AP: -1.5,
                S.IN_GAP_P: 14.25, S.IN_NPLAN: 3, S.IN_PLAN: -1.0, S.IN_PLAN + 1: -2.0, S.IN_PLAN + 2: -3.0}
    assert {i: buf[i] for i in expected} == expected
    S.write_input(buf, dataclasses.replace(s, pred_plan=(-4.0,)), 10)
    assert (buf[S.IN_NPLAN], buf[S.IN_PLAN], buf[S.IN_PLAN + 1]) == (1, -4.0, -2.0)
    S.write_input(buf, dataclasses.replace(s, pred_plan=tuple(range(12))), 10)  # cut to the horizon
    assert buf[S.IN_NPLAN] == 10 and list(buf[S.IN_PLAN:S.IN_PLAN + 10]) == list(range(10))
    r = sdhl.step(STATES[0])
    with pytest.raises(AttributeError):
        r.u0 = 99.0  # type: ignore[misc]
    assert r._replace(status="x").u0 == r.u0 and r.status == "ok"


@given(
    v=st.floats(0, 60), a=st.floats(-15, 15), dv=st.floats(-20, 20), gap=st.floats(0, 300),
    s=st.floats(0, 300), rr=st.floats(-40, 40), a_l=st.floats(-15, 15),
)
@settings(max_examples=300, deadline=None)
def test_command_always_within_bounds(v, a, dv, gap, s, rr, a_l):
    ctrl = controller(SDHL)
    v_l = min(max(v + dv, 0.0), 60.0)
    r = ctrl.step(ControllerInput(1, v, a, v_l, a_l, gap, s, rr, v_l, a_l, gap))
    assert SDHL.vehicle.a_min <= r.u0 <= SDHL.vehicle.a_max
    assert all(SDHL.vehicle.a_min <= u <= SDHL.vehicle.a_max for u in r.U)
    assert r.ok, r.status


def test_solver_fault_returns_bounded_fallback_and_says_so():
    ctrl = controller(SDHL)
    # A NaN bypassing validation reaches the C, which refuses it: the step must still command inside the bounds.
    r = ctrl.step(ControllerInput(1, 17.0, 0.0, float("nan"), 0.0, 15.0, 19.4, 0.0, 17.0, 0.0, 15.0))
    assert r.status == "fallback:bad_input"
    assert SDHL.vehicle.a_min <= r.u0 <= SDHL.vehicle.a_max
    # A solver that reports a numerical failure (injected at the C boundary)
    ctrl._step = lambda *args: 2  # noqa: SLF001 - fault injection
    r = ctrl.step(STATES[0])
    assert r.status == "fallback:numerical"
    assert SDHL.vehicle.a_min <= r.u0 <= SDHL.vehicle.a_max
    # A solver that claims success but leaves a non-finite command
    def nan_step(*args):
        ctrl._U[0] = float("nan")  # noqa: SLF001
        return 0

    ctrl._step = nan_step  # noqa: SLF001
    r = ctrl.step(STATES[0])
    assert r.status == "fallback:non_finite"
    assert SDHL.vehicle.a_min <= r.u0 <= SDHL.vehicle.a_max
    ctrl._step = lambda *args: 2  # noqa: SLF001
    # closing fast on a short gap: the fallback brakes
    r = ctrl.step(ControllerInput(1, 20.0, 0.0, 10.0, 0.0, 8.0, 19.4, 0.0, 10.0, 0.0, 8.0))
    assert r.u0 == SDHL.vehicle.a_min


def test_generated_c_compiles_clean_with_hardened_warnings(tmp_path):
    """Every generated unit (step, backup, CasADi's condensing) under -Wall -Wextra -Wconversion -Wshadow -Werror."""
    from codegen.generate import CFLAGS, backup_link_flags, compile_sources, generate_sources

    assert {"-Wall", "-Wextra", "-Wconversion", "-Wshadow", "-Werror"} <= set(CFLAGS)
    include = [f for f in backup_link_flags() if f.startswith("-I")]
    for config in (SDHL, BASELINE, SdhlConfig(vehicle=Vehicle(tau_a=0.3), tree=TreeSpec(horizon=6, n_max=17))):
        sources = generate_sources(config)
        for name, text in sources.items():
            (tmp_path / name).write_text(text)
        compile_sources([tmp_path / n for n in sources if n.endswith(".c")], tmp_path / "lib.so", backup_link_flags())
        for unit in (n for n in sources if n.endswith(".c")):
            proc = subprocess.run(["gcc", "-std=gnu99", "-O2", "-Wall", "-Wextra", "-Wconversion", "-Wshadow",
                                   "-Werror", *include, "-c", str(tmp_path / unit), "-o", str(tmp_path / "u.o")],
                                  capture_output=True, text=True)
            assert proc.returncode == 0, (unit, proc.stderr)
        assert all(t.startswith("/* AUTOGENERATED") for n, t in sources.items() if n.endswith(".c"))


def test_runtime_does_not_import_casadi():
    controller(SDHL)  # make sure the library exists
    code = (
        "import sys, json\n"
        "from sdhl_runtime import Controller\n"
        "from sdhl_runtime.cli import main\n"
        "from sdhl_runtime.state import ControllerInput\n"
        f"c = Controller(build_dir={str(ROOT / 'build' / 'test-solvers')!r})\n"
        "c.step(ControllerInput(1, 17.0, 0.0, 17.0, 0.0, 15.0, 19.4, 0.0, 17.0, 0.0, 15.0))\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('casadi', 'codegen')]\n"
        "print(json.dumps(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


def test_branch_distribution_uses_driver_model():
    """At the OVM equilibrium gap the mean acceleration is zero and the central interval holds most mass."""
    d = SDHL.driver
    v = 17.0
    s_eq = d.s_c * (math.atanh(2 * v / d.v0 - math.tanh(d.alpha)) + d.alpha)
    p, a = branch_distribution(d, v, s_eq, 0.1, -5.0, 3.0)
    best = int(np.argmax(p))
    assert -8 / 7 * 0.5 < a[best] < 8 / 7 * 0.75
    assert p[best] > 0.75


# The state of the solver issue: x0 at the hinge kink (gap 12.9 m, desired 15 - e 2 = 13 m). Before the fix the
# IPM stalled on a hinge-dual residual that rounding kept 1.4e-7 above its tolerance and returned max_iter.
KINK_STATE = ControllerInput(1, 2.64, -0.45, 2.35, 0.81, 12.9, 16.26, 3.26, 2.35, 0.81, 12.9)


def _kink_sweep(n: int, seed: int) -> list[ControllerInput]:
    """States whose predecessor gap straddles the hinge kink, with inputs and speeds at their extremes."""
    rng = np.random.default_rng(seed)
    kink = SDHL.vehicle.desired_gap - SDHL.weights.e
    out = []
    for i in range(n):
        k = 1 + i % 2
        v = float(rng.choice([0.0, 0.3, rng.uniform(0.0, 35.0)]))
        gap = kink + float(rng.uniform(-0.5, 0.5))
        v_p = max(0.0, v + float(rng.uniform(-5.0, 5.0)))
        a, a_p = (float(rng.choice([SDHL.vehicle.a_min, SDHL.vehicle.a_max, rng.uniform(-5, 3)])) for _ in "ab")
        s, rr = float(rng.uniform(3.0, 60.0)), float(rng.uniform(-5.0, 5.0))
        if k == 1:
            out.append(ControllerInput(1, v, a, v_p, a_p, gap, s, max(rr, -v_p), v_p, a_p, gap))
        else:
            v_l = max(0.0, v_p + float(rng.uniform(-3, 3)))
            plan = tuple(float(x) for x in rng.uniform(-5, 3, size=int(rng.integers(0, 11))))
            out.append(ControllerInput(2, v, a, v_l, float(rng.uniform(-5, 3)), gap + 19.5 + float(rng.uniform(-3, 3)),
                                       s, max(rr, -v_l), v_p, a_p, gap, plan))
    return out


@pytest.mark.parametrize("nodes", [10, 50, 200, 1000])
def test_step_converges_at_the_hinge_kink_and_matches_clarabel(nodes):
    config = SDHL.with_nodes(nodes)
    ctrl = controller(config)
    r = ctrl.step(KINK_STATE)
    assert r.ok and r.iterations < 30 and r.kkt_residual <= 1e-8, (r.status, r.iterations, r.kkt_residual)
    for s in [KINK_STATE, *_kink_sweep(120, seed=nodes)]:
        r = ctrl.step(s)
        assert r.ok, (r.status, s)
        assert r.kkt_residual <= 1e-8
        ref = solve_reference(node_qp(config, s))
        assert abs(r.u0 - ref.U[0]) <= 1e-6, (s, r.u0, ref.U[0])
        assert r.objective == pytest.approx(ref.objective, rel=1e-6)


def test_generate_rebuilds_when_the_c_template_changes(tmp_path, monkeypatch):
    """The spec hash covers the configuration; the build digest covers the rest (template, flags, versions)."""
    import codegen.generate as gen

    template = tmp_path / "qp_template.c"
    template.write_text(gen.SOLVER_UNITS["qp.c"].read_text())
    monkeypatch.setitem(gen.SOLVER_UNITS, "qp.c", template)
    gen.build_digest.cache_clear()
    config = SDHL.with_nodes(8)
    assert gen.build(config, tmp_path / "b").reused is False
    assert gen.build(config, tmp_path / "b").reused is True
    template.write_text(template.read_text() + "\n/* one more byte */\n")
    gen.build_digest.cache_clear()
    assert gen.build(config, tmp_path / "b").reused is False
    monkeypatch.undo()
    gen.build_digest.cache_clear()


def test_backup_qp_solver_takes_over_when_the_ipm_fails():
    """With the interior-point method capped at 2 iterations (it fails on every state), the compiled step solves
    the same QP with DAQP instead: status ok, said in ``solver``, and the same optimum as Clarabel."""
    config = SDHL
    ctrl = controller(config)
    capped = controller(config)  # a second instance: its own workspace, so the cap is its own
    capped.set_ipm_iter_cap(2)
    used = 0
    for s in [KINK_STATE, *STATES[:60], *_kink_sweep(60, seed=7)]:
        free, forced = ctrl.step(s), capped.step(s)
        assert free.ok and free.solver == "ipm"
        assert forced.ok, forced.status
        used += forced.solver == "daqp"
        ref = solve_reference(node_qp(config, s))
        assert abs(forced.u0 - ref.U[0]) <= 1e-6, (s, forced.u0, ref.U[0])
        assert forced.objective == pytest.approx(ref.objective, rel=1e-7)
    assert used == 121
    # the like-for-like peer entry point: the last QP solved by DAQP alone, timed in C
    status, iterations, qp_us, U = ctrl.solve_backup()
    assert status == "ok" and iterations > 0 and qp_us > 0 and len(U) == ctrl.step(s).depth


@pytest.mark.parametrize("driver", [
    {"model": "fvdm", "lam": 0.5},
    {"model": "ou_fvdm", "lam": 0.4, "tau_r": 1.5, "sigma0": 1.0},
    {"model": "ou_fvdm", "lam": 0.4, "tau_r": 1.5, "sigma0": 4.0, "branching": "gauss_hermite", "branches": 3},
    {"branching": "gauss_hermite", "branches": 5, "sigma0": 2.0},
    {"model": "ou_fvdm", "lam": 0.4, "tau_r": 1.5, "sigma0": 1.0, "branching": "gauss_hermite", "branches": 3,
     "tau_hv": 1.2},
    {"model": "ou_fvdm", "lam": 0.4, "tau_r": 1.5, "sigma0": 2.0, "branching": "gauss_hermite", "branches": 3,
     "spread": "flat"},
    {"sigma0": 3.0, "spread": "flat"},
])
def test_leader_models_and_quadrature_branching_match_the_reference(driver):
    """Every leader model and branching of the params: the compiled tree equals the reference's node for node,
    and the step equals Clarabel on the reference QP (with ``tau_hv``, behind HVs that brake, some to a stop
    within the horizon, or speed up)."""
    config = SDHL.with_driver(**driver)
    ctrl = controller(config)
    for i, s in enumerate([*STATES[:60], *_kink_sweep(30, seed=3)]):
        if config.driver.tau_hv > 0:
            s = dataclasses.replace(s, hv_accel=(-8.0, -2.5, 0.0, 1.5)[i % 4])
        r = ctrl.step(s)
        assert r.ok, r.status
        tree, ref = ctrl.tree(), build_tree(config, s)
        for name in ("parent", "depth", "prob", "a_leader", "v_leader", "radar_gap"):
            np.testing.assert_allclose(tree[name], getattr(ref, name), rtol=1e-12, atol=1e-12, err_msg=name)
        sol = solve_reference(node_qp(config, s))
        assert abs(r.u0 - sol.U[0]) <= 1e-5


def test_a_braking_hv_makes_the_leader_brake_in_the_prediction_and_the_follower_earlier():
    """With ``tau_hv`` the HV's measured acceleration moves it in the tree: behind an HV braking at 4 m/s^2 the
    leader's predicted speed and radar gap 1 s ahead are lower and the follower brakes earlier than behind one that
    keeps its speed. Without ``tau_hv`` the step ignores the input (bit for bit)."""
    s = ControllerInput(1, 15.0, 0.0, 15.0, 0.0, 15.0, 25.0, 0.0, 15.0, 0.0, 15.0)
    braking = dataclasses.replace(s, hv_accel=-4.0)
    calibrated = load_driver_params("calibrated").with_driver(tau_hv=0.0)
    with_hv = controller(calibrated.with_driver(tau_hv=2.0))
    steady, brake = with_hv.step(s), with_hv.step(braking)
    assert brake.ok and steady.ok
    # the leader's mean speed at 1 s (the calibrated human reacts slowly: tau_r 2 s) and its radar gap (the HV
    # travels about 1.5 m less in that second)
    assert brake.prediction[0] < steady.prediction[0] - 0.03
    assert brake.prediction[2] < steady.prediction[2] - 1.0
    assert brake.u0 < steady.u0 - 0.05
    without = controller(calibrated)
    a, b = without.step(braking), without.step(s)
    assert (a.U, a.prediction, a.objective) == (b.U, b.prediction, b.objective)


@pytest.mark.parametrize("nodes", [50, 12])
def test_quadrature_trees_reach_the_full_horizon(nodes):
    """Gauss-Hermite branching with the shipped (calibrated) params: the 3-point weights (1/6, 2/3, 1/6) would stop
    a best-first 50-node tree at depth 9 of 10, leaving the plan's last input without a node. The tree grows
    best-first until the nodes left are what the horizon needs, then spends them on the chain of most probable
    children from the most probable deepest node: every tree reaches depth N with every node of the budget, its
    best-first part is the start of the best-first order (the first nodes of a 200-node tree), and the compiled
    tree equals the reference node for node."""
    config = load_driver_params("calibrated").with_nodes(nodes)
    N = config.tree.horizon
    ctrl = controller(config)
    wide = config.with_nodes(200)
    for s in STATES[:40]:
        r = ctrl.step(s)
        assert r.ok and r.depth == N and len(r.U) == N
        tree, ref = ctrl.tree(), build_tree(config, s)
        assert tree["parent"] == ref.parent and max(ref.depth) == N
        np.testing.assert_allclose(tree["prob"], ref.prob, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tree["a_leader"], ref.a_leader, rtol=1e-12, atol=1e-12)
        if len(ref.parent) < nodes:  # a standing leader has no spread: one branch per node, a chain
            assert all(p == 1.0 for p in ref.p_branch) and len(ref.parent) == N + 1
            continue
        # the chain: the trailing nodes whose parent is the node before them, each at the largest weight
        k = nodes - 1
        while ref.parent[k] == k - 1 and ref.depth[k - 1] >= max(ref.depth[:k - 1]) and k > 1:
            k -= 1
        head = ref.parent[k]
        best_first = build_tree(wide, s)
        assert best_first.parent[:k] == ref.parent[:k] and best_first.prob[:k] == ref.prob[:k]
        deepest = [i for i in range(k) if ref.depth[i] == max(ref.depth[:k])]
        assert head == max(deepest, key=lambda i: (ref.prob[i], -i))
        assert all(ref.p_branch[i] == pytest.approx(2.0 / 3.0, rel=1e-12) for i in range(k, nodes))


def test_gauss_hermite_branches_carry_the_predictive_moments():
    """Quadrature branching: weights sum to one and reproduce the predictive mean and variance (unclipped)."""
    from sdhl_runtime.driver_model import quadrature_branches

    for m in (2, 3, 5):
        p, a = quadrature_branches(0.4, 0.7, -50.0, 50.0, m)
        assert sum(p) == pytest.approx(1.0, abs=1e-14)
        mean = sum(pi * ai for pi, ai in zip(p, a))
        assert mean == pytest.approx(0.4, abs=1e-12)
        assert sum(pi * (ai - mean) ** 2 for pi, ai in zip(p, a)) == pytest.approx(0.49, rel=1e-12)
    p, a = quadrature_branches(0.4, 0.0, -5.0, 3.0, 3)  # standstill: one branch
    assert p == [0.0, 1.0, 0.0] and a[1] == 0.4


@pytest.mark.parametrize("alpha,nodes", [(0.9, 50), (0.5, 200), (0.99, 50)])
def test_cvar_risk_matches_the_reference_and_the_backup(alpha, nodes):
    """risk: cvar -- the compiled step (one eta, merged slack rows) against the reference written node by node
    (Clarabel on the R-U form; the objective from a sorting CVaR), and the DAQP backup on the same QP."""
    config = dataclasses.replace(SDHL.with_nodes(nodes), weights=dataclasses.replace(SDHL.weights, risk="cvar",
                                                                                      cvar_alpha=alpha))
    ctrl, capped = controller(config), controller(config)
    capped.set_ipm_iter_cap(2)
    for s in [KINK_STATE, *STATES[:50], *_kink_sweep(40, seed=round(alpha * 100))]:
        r = ctrl.step(s)
        assert r.ok and r.solver == "ipm" and r.kkt_residual <= 1e-8, (r.status, s)
        ref = solve_reference(node_qp(config, s))
        assert abs(r.u0 - ref.U[0]) <= 1e-6, (s, r.u0, ref.U[0])
        assert r.objective == pytest.approx(ref.objective, rel=1e-8)
        b = capped.step(s)
        assert b.ok and b.solver == "daqp" and abs(b.u0 - r.u0) <= 1e-6


def test_cvar_of_is_the_tail_mean():
    from codegen.reference import cvar_of

    loss, q = np.array([0.0, 1.0, 2.0, 10.0]), np.array([0.4, 0.3, 0.2, 0.1])
    assert cvar_of(loss, q, 0.9) == pytest.approx(10.0)
    assert cvar_of(loss, q, 0.8) == pytest.approx((0.1 * 10 + 0.1 * 2) / 0.2)
    # the Rockafellar-Uryasev minimum over eta gives the same number
    etas = np.linspace(-1, 11, 12001)
    ru = min(e + np.sum(q * np.maximum(loss - e, 0.0)) / 0.2 for e in etas)
    assert ru == pytest.approx(cvar_of(loss, q, 0.8), abs=1e-3)


def test_cvar_alpha_out_of_range_is_refused():
    from sdhl_runtime.config import Weights
    from sdhl_runtime.errors import ConfigError

    for bad in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(ConfigError, match="cvar_alpha"):
            Weights(risk="cvar", cvar_alpha=bad)
    with pytest.raises(ConfigError, match="weights.risk"):
        Weights(risk="var")


def test_iso15622_limits_bound_the_plan_by_speed_and_match_the_reference():
    """limits: iso15622 -- the QP's box follows ISO 15622's envelope at the ego speed (-5..4 below 5 m/s,
    -3.5..2 above 20 m/s, linear between); the compiled bounds equal the config's; the step equals Clarabel."""
    import ctypes

    config = dataclasses.replace(SDHL, vehicle=dataclasses.replace(SDHL.vehicle, limits="iso15622"))
    ctrl = controller(config)
    fn = getattr(ctrl._lib, f"{config.solver_name}_command_bounds")
    fn.argtypes = (ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p)
    lo, hi = ctypes.c_double(), ctypes.c_double()
    # ISO 15622's envelope inside the vehicle's [-5, 3]: its +4 below 5 m/s is capped at 3
    for v, want in ((0.0, (-5.0, 3.0)), (5.0, (-5.0, 3.0)), (12.5, (-4.25, 3.0)),
                    (16.0, (-3.9, 4.0 - 2.0 * 11.0 / 15.0)), (20.0, (-3.5, 2.0)), (33.0, (-3.5, 2.0))):
        fn(v, ctypes.byref(lo), ctypes.byref(hi))
        assert (lo.value, hi.value) == pytest.approx(want, abs=1e-12)
        assert config.vehicle.command_bounds(v) == pytest.approx(want, abs=1e-12)
    assert config.vehicle.command_envelope == (-5.0, 3.0)
    assert config.vehicle.jerk_limit(0.0) == 5.0 and config.vehicle.jerk_limit(30.0) == 2.5
    assert SDHL.vehicle.jerk_limit(10.0) is None
    at_bound = 0
    for s in [*STATES[:80], *_kink_sweep(40, seed=5)]:
        r = ctrl.step(s)
        assert r.ok, r.status
        lo_v, hi_v = config.vehicle.command_bounds(s.v)
        assert all(lo_v - 1e-9 <= u <= hi_v + 1e-9 for u in r.U)
        at_bound += any(abs(u - lo_v) < 1e-6 or abs(u - hi_v) < 1e-6 for u in r.U[:r.depth])
        ref = solve_reference(node_qp(config, s))
        assert abs(r.u0 - ref.U[0]) <= 1e-6 and r.objective == pytest.approx(ref.objective, rel=1e-8)
    assert at_bound >= 20


@pytest.mark.parametrize("driver, risk, power", [("paper", "hinge", 1.0), ("calibrated", "hinge", 1.0),
                                                 ("calibrated", "cvar", 1.0), ("calibrated", "hinge", 0.5)])
def test_per_depth_node_weights_match_the_reference_and_weigh_every_depth(driver, risk, power):
    """weights.node_weight "per_depth": every node's weight is its probability within its depth (with
    ``depth_power`` g: over its depth's mass to the power g). The compiled step against the node-by-node reference
    (Clarabel, on the reference's own weights, which sum to 1 at every depth the tree reaches, or to the mass to the
    power 1 - g) and the DAQP backup."""
    from sdhl_runtime.config import load_driver_params

    base = load_driver_params(driver)
    config = dataclasses.replace(base, weights=dataclasses.replace(base.weights, node_weight="per_depth", risk=risk,
                                                                   depth_power=power))
    ctrl, capped = controller(config), controller(config)
    capped.set_ipm_iter_cap(2)
    thin = 0
    for s in [KINK_STATE, *STATES[:40], *_kink_sweep(20, seed=5)]:
        r = ctrl.step(s)
        assert r.ok and r.kkt_residual <= 1e-8, (r.status, s)
        qp = node_qp(config, s)
        ref = solve_reference(qp)
        assert abs(r.u0 - ref.U[0]) <= 1e-6, (s, r.u0, ref.U[0])
        assert r.objective == pytest.approx(ref.objective, rel=1e-8)
        b = capped.step(s)
        assert b.ok and b.solver == "daqp" and abs(b.u0 - r.u0) <= 1e-6
        w = qp.weights()
        depth = np.array(qp.tree.depth)
        for d in range(1, qp.tree.max_depth + 1):
            mass = np.array(qp.tree.prob)[depth == d].sum()
            assert w[depth == d].sum() == pytest.approx(mass ** (1.0 - power), abs=1e-12)
        thin += int(np.array(qp.tree.prob)[depth == qp.tree.max_depth].sum() < 0.5)
    if driver == "calibrated":
        assert thin >= 10  # states whose deepest level holds under half the mass: there the weights differ


def test_node_weight_is_checked_and_read_from_a_params_file(tmp_path):
    import json

    from sdhl_runtime.config import Weights, load_driver_params
    from sdhl_runtime.errors import ConfigError

    with pytest.raises(ConfigError, match="weights.node_weight"):
        Weights(node_weight="uniform")
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"driver": {}, "weights": {"node_weight": "per_depth"}}))
    config = load_driver_params(path)
    assert config.weights.node_weight == "per_depth" and config.params_json()["node_weight"] == "per_depth"
    assert spec_hash(config) != spec_hash(SdhlConfig())
    # the power between the two weightings: checked, read, hashed (the default leaves the hash as it was)
    for bad in (1.5, -0.1, math.nan):
        with pytest.raises(ConfigError, match="weights.depth_power"):
            Weights(node_weight="per_depth", depth_power=bad)
    with pytest.raises(ConfigError, match="per_depth only"):
        Weights(depth_power=0.5)
    path.write_text(json.dumps({"driver": {}, "weights": {"node_weight": "per_depth", "depth_power": 0.5}}))
    half = load_driver_params(path)
    assert half.weights.depth_power == 0.5 and half.params_json()["depth_power"] == 0.5
    assert spec_hash(half) not in (spec_hash(config), spec_hash(SdhlConfig()))
    assert "depth_power" not in config.to_dict()["weights"]


def test_depth_power_zero_is_the_probability_weighting():
    """per_depth with depth_power 0 divides by nothing: the compiled step of the paper's probability weights,
    command for command, on closed-loop and kink states (two differently generated libraries)."""
    from sdhl_runtime.config import load_driver_params

    base = load_driver_params("calibrated")
    prob = dataclasses.replace(base, weights=dataclasses.replace(base.weights, node_weight="probability"))
    zero = dataclasses.replace(base, weights=dataclasses.replace(base.weights, node_weight="per_depth",
                                                                 depth_power=0.0))
    a, b = controller(prob), controller(zero)
    for s in [KINK_STATE, *STATES[:40], *_kink_sweep(20, seed=7)]:
        ra, rb = a.step(s), b.step(s)
        assert ra.ok and rb.ok and abs(ra.u0 - rb.u0) <= 1e-9 and ra.objective == pytest.approx(rb.objective,
                                                                                               rel=1e-9)


def test_the_calibrated_hinge_weight_does_not_turn_a_short_opening_gap_into_full_brake_then_full_throttle():
    """docs/safety.md, the hinge's weight with per-depth node weights: follower 1 is 6 m inside the desired gap (4 m
    beyond e) at nearly the leader's speed, the leader pulling away (a state of the hard grid's 1 s frame loss).
    No input clears the shortfall within the horizon. With every depth carrying Table 2's M = 1000, the plan is an
    exact penalty: full braking, then full throttle. The shipped calibrated M = 100 brakes less and never at the
    bound (-4.56 m/s^2 since the tree reaches the full horizon, -3.1 at depth 9). Both plans are checked against the
    node-by-node reference."""
    from sdhl_runtime.config import load_driver_params

    shipped = load_driver_params("calibrated")
    table2_m = dataclasses.replace(shipped, weights=dataclasses.replace(shipped.weights, M=SdhlConfig().weights.M))
    s = ControllerInput(1, 6.14, -4.98, 5.98, 1.17, 8.99, 12.47, 1.02, 5.98, 1.17, 8.99)
    plans = {}
    for name, config in (("shipped", shipped), ("M1000", table2_m)):
        ctrl = controller(config)
        r = ctrl.step(s)
        ref = solve_reference(node_qp(config, s))
        assert r.ok and abs(r.u0 - ref.U[0]) <= 1e-6, (name, r.status, r.u0, ref.U[0])
        plans[name] = list(r.U[:r.depth])
    lo, hi = ctrl.a_min, ctrl.a_max  # the same vehicle in both

    def bang_bang(U: list[float]) -> bool:
        return min(U) <= lo + 1e-6 and max(U) >= hi - 1e-6

    assert shipped.weights.M == 100.0 and shipped.weights.node_weight == "per_depth"
    assert bang_bang(plans["M1000"]) and plans["M1000"][0] <= lo + 1e-6
    assert not bang_bang(plans["shipped"]) and min(plans["shipped"]) > lo + 0.1
