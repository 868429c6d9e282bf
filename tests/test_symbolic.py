"""The model's one symbolic source (codegen/symbolic.py) against the independent numpy references.

The compiled step takes its leader models, its parameter check, Definition 1's initial state and free response
from CasADi expressions generated into ``<prefix>_model.c``. These tests call those generated functions in the
compiled library and compare them with ``sdhl_runtime.driver_model`` and ``codegen.model`` (written from the
paper, by hand), bit for bit where the operations are the same; and show that a new leader model is one symbolic
function, with no C to write.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math

import numpy as np
import pytest

from codegen import symbolic
from codegen.model import LinearModel
from sdhl_runtime.config import DRIVER_SCHEMA, MODELS, DriverModel, SdhlConfig, Vehicle
from sdhl_runtime.driver_model import branch_moments, hv_speeds
from sdhl_runtime.state import ControllerInput
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.solver import DRIVER_PARAMS, IN_V0, driver_vector

from _solvers import controller
from test_controller import STATES

_DP = ctypes.POINTER(ctypes.c_double)


def _call(lib, name: str, args: list[np.ndarray], n_out: list[int]) -> list[np.ndarray]:
    """Call a CasADi-generated function of the library (arg/res pointer arrays, no work arrays)."""
    fn = getattr(lib, name)
    fn.restype = ctypes.c_int
    keep = [np.ascontiguousarray(a, dtype=float) for a in args]
    outs = [np.zeros(n) for n in n_out]
    arg = (_DP * len(keep))(*(a.ctypes.data_as(_DP) for a in keep))
    res = (_DP * len(outs))(*(o.ctypes.data_as(_DP) for o in outs))
    assert fn(arg, res, None, None, 0) == 0
    return outs


def _config(model: str, spread: str = "sqrt_v") -> SdhlConfig:
    driver = DriverModel(model=model, lam=0.4 if model != "paper" else 0.0, tau_r=1.7 if model == "ou_fvdm" else 1.0,
                         branching="gauss_hermite" if model == "ou_fvdm" else "paper", spread=spread)
    return dataclasses.replace(SdhlConfig(), driver=driver)


def _random_parameters(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(5, 40), rng.uniform(0.05, 3), rng.uniform(2, 30), rng.uniform(-1, 4),
                     rng.uniform(0, 2), rng.uniform(0, 1.5), rng.uniform(0.3, 5)])


@pytest.mark.parametrize("model,spread", [(m, "sqrt_v") for m in MODELS] + [("ou_fvdm", "flat"), ("paper", "flat")])
def test_generated_leader_moments_equal_the_numpy_reference_bit_for_bit(model, spread):
    config = _config(model, spread)
    lib = controller(config)._lib
    rng = np.random.default_rng(7)
    v = config.vehicle
    for k in range(2000):
        p = _random_parameters(rng)
        # standstill (no spread), a hair below it, and (flat) the ramp below 1 m/s
        speed = 0.0 if k % 10 == 0 else rng.uniform(-0.5, 2.0) if k % 10 == 1 else rng.uniform(-0.5, 40)
        x = np.array([speed, rng.uniform(-5, 150), rng.uniform(-9, 4), rng.uniform(0, 40)])
        mean, sd = _call(lib, f"{config.solver_name}_leader_moments", [p, x], [1, 1])
        ref = dataclasses.replace(config.driver, **dict(zip(DRIVER_PARAMS, p)))
        want = branch_moments(ref, x[0], x[1], v.dt, x[2], x[3] - x[0], v.a_min, v.a_max)
        assert (mean[0], sd[0]) == want, (p, x)


def test_the_step_uses_the_generated_model_for_its_tree():
    """The children of the root are distributed as the generated moments say, for the model at run time."""
    config = _config("ou_fvdm")
    ctrl = controller(config)
    s = STATES[0]
    r = ctrl.step(s)
    assert r.ok
    tree = ctrl.tree()
    kids = [i for i, parent in enumerate(tree["parent"]) if parent == 0]
    d = config.driver
    mean, sd = branch_moments(d, s.v_leader, s.leader_radar_gap, config.vehicle.dt, s.a_leader, s.leader_range_rate,
                              config.vehicle.a_min, config.vehicle.a_max)
    z, w = symbolic_gauss_hermite(d.branches)
    got = sorted(tree["a_leader"][i] for i in kids)
    assert got == pytest.approx(sorted(min(max(mean + sd * zi, -5.0), 3.0) for zi in z), abs=1e-12)
    assert sorted(tree["p_branch"][i] for i in kids) == pytest.approx(sorted(w), abs=1e-15)


@pytest.mark.parametrize("spread", ["sqrt_v", "flat"])
def test_the_trees_spread_follows_the_configured_speed_dependence(spread):
    """The root's Gauss-Hermite children spread by ``sigma0 sqrt(v dt)`` (sqrt_v), or by ``sigma0 sqrt(dt)`` at any
    speed above 1 m/s and linearly less below it (flat): measured on the compiled step's tree at four leader speeds,
    against the analytic spread."""
    config = _config("ou_fvdm", spread)
    ctrl = controller(config)
    d, dt = config.driver, config.vehicle.dt
    z_max = max(symbolic_gauss_hermite(d.branches)[0])
    for v_l in (0.5, 3.0, 12.0, 27.0):
        # the leader at its equilibrium-ish state: a small mean, so no child is clipped at the bounds
        r = ctrl.step(ControllerInput(2, v_l, 0.0, v_l, 0.0, 40.0, 25.0, 0.0, v_l, 0.0, 15.0))
        assert r.ok
        tree = ctrl.tree()
        kids = sorted(tree["a_leader"][i] for i, parent in enumerate(tree["parent"]) if parent == 0)
        assert -5.0 < kids[0] and kids[-1] < 3.0
        want = d.sigma0 * math.sqrt(dt) * (math.sqrt(v_l) if spread == "sqrt_v" else min(v_l / 1.0, 1.0))
        assert (kids[-1] - kids[0]) / (2.0 * z_max) == pytest.approx(want, rel=1e-9)


def test_the_spread_is_a_params_file_field_that_leaves_the_papers_spec_hash(tmp_path):
    from sdhl_runtime.config import load_driver_params, spec_hash

    path = tmp_path / "flat.json"
    path.write_text('{"driver": {"model": "ou_fvdm", "spread": "flat"}}')
    flat = load_driver_params(path)
    assert flat.driver.spread == "flat" and flat.params_json()["driver"]["spread"] == "flat"
    # the paper's spread is not in the hash payload, so every library generated before stays valid
    assert "spread" not in SdhlConfig().to_dict()["driver"]
    assert spec_hash(flat) != spec_hash(flat.with_driver(spread="sqrt_v"))
    path.write_text('{"driver": {"spread": "wide"}}')
    with pytest.raises(ConfigError, match="driver.spread.*sqrt_v, flat"):
        load_driver_params(path)


def symbolic_gauss_hermite(m: int) -> tuple[list[float], list[float]]:
    x, w = np.polynomial.hermite.hermgauss(m)
    return list(x * math.sqrt(2.0)), list(w / math.sqrt(math.pi))


@pytest.mark.parametrize("vehicle", [Vehicle(), Vehicle(dt=0.05, tau_a=0.8, desired_gap=20.0, vehicle_length=5.0)])
def test_the_discrete_model_is_definition_1_of_the_numpy_reference(vehicle):
    config = dataclasses.replace(SdhlConfig(), vehicle=vehicle)
    sym, ref = symbolic.discrete(config), LinearModel.from_config(config)
    assert np.array_equal(sym.A, ref.A) and np.array_equal(sym.B, ref.B) and np.array_equal(sym.C, ref.C)
    assert np.array_equal(symbolic.input_response(config), ref.input_response(config.tree.horizon))


def test_the_generated_free_response_and_initial_state_are_definition_1():
    config = SdhlConfig()
    lib = controller(config)._lib
    ref = LinearModel.from_config(config)
    rng = np.random.default_rng(3)
    veh = config.vehicle
    for _ in range(200):
        x, w = rng.normal(0, 5, 5), rng.normal(0, 3, 2)
        (nxt,) = _call(lib, f"{config.solver_name}_free_step", [x, w], [5])
        assert nxt == pytest.approx(ref.A @ x + ref.C @ w, rel=1e-15, abs=1e-14)
        k = int(rng.integers(1, 4))
        m = np.array([k, *rng.uniform(0, 30, 6)])
        (x0,) = _call(lib, f"{config.solver_name}_initial_state", [m], [5])
        v, a, v_l, gap_l, v_p, gap_p = m[1:]
        want = [k * veh.desired_gap + (k - 1) * veh.vehicle_length - gap_l, v_l - v, veh.desired_gap - gap_p,
                v_p - v, a]
        assert list(x0) == want


@pytest.mark.parametrize("name, region", DRIVER_SCHEMA)
def test_the_generated_parameter_check_is_the_schema(name, region):
    """One table says where each parameter is valid: DriverModel refuses exactly what the step refuses."""
    config = _config("ou_fvdm")
    ctrl = controller(config)
    lib = ctrl._lib
    for value in (-1.0, -1e-300, 0.0, 1e-300, 2.0):
        p = np.array(driver_vector(config.driver))
        p[DRIVER_PARAMS.index(name)] = value
        (ok,) = _call(lib, f"{config.solver_name}_driver_valid", [p], [1])
        try:
            dataclasses.replace(config.driver, **{name: value})
            accepted = True
        except ConfigError:
            accepted = False
        assert bool(ok[0]) == accepted, (name, value)
        want = {"positive": value > 0, "non_negative": value >= 0, "finite": True}[region]
        assert accepted == want
        # and the compiled step answers an invalid model with its bounded fallback
        ctrl._in[IN_V0 + DRIVER_PARAMS.index(name)] = value
        r = ctrl.step(STATES[0])
        assert r.ok == accepted or (not accepted and r.status == "fallback:bad_input")
        ctrl.set_driver(None)


def test_a_new_leader_model_is_one_symbolic_function(monkeypatch, tmp_path):
    """Adding a leader model: one entry of LEADER_MEANS (and its name in MODELS); the generator emits its C and
    the compiled tree branches on it -- here a toy IDM-like law, checked against its own formula."""
    import casadi as ca

    from codegen.generate import build
    from sdhl_runtime import config as config_module
    from sdhl_runtime.solver import Controller

    def toy(p, x, env):
        return ca.fmin(p["beta"] * (1.0 - (x["v"] / p["v0"]) ** 4) - x["v"] * (x["v"] - x["v_hv"]) / x["s"], 2.0)

    monkeypatch.setitem(symbolic.LEADER_MEANS, "toy", toy)
    monkeypatch.setattr(config_module, "MODELS", (*MODELS, "toy"))
    config = dataclasses.replace(SdhlConfig(), driver=DriverModel(model="toy"))
    build(config, tmp_path)
    ctrl = Controller(config, build_dir=tmp_path)
    s = STATES[0]
    assert ctrl.step(s).ok
    d, v = config.driver, s.v_leader
    mean = min(d.beta * (1.0 - (v / d.v0) ** 4) - v * (v - (v + s.leader_range_rate)) / s.leader_radar_gap, 2.0)
    x = np.array([v, s.leader_radar_gap, s.a_leader, v + s.leader_range_rate])
    got, _ = _call(ctrl._lib, f"{config.solver_name}_leader_moments", [np.array(driver_vector(d)), x], [1, 1])
    assert got[0] == pytest.approx(mean, rel=1e-14)
    tree = ctrl.tree()
    kids = [i for i, parent in enumerate(tree["parent"]) if parent == 0]
    probs = [tree["p_branch"][i] for i in kids]
    # the paper's intervals around that mean: the most likely child is the interval holding it
    best = kids[int(np.argmax(probs))]
    width = (3.0 - -5.0) / d.intervals
    assert abs(tree["a_leader"][best] - mean) <= width
    # its online estimator would need a linear form written by hand: refused in one line, not guessed
    with pytest.raises(ConfigError, match="no linear form"):
        Controller(config.with_adapt(True), build_dir=tmp_path)


def test_the_build_digest_covers_the_symbolic_source(tmp_path, monkeypatch):
    """An edit of the model's symbolic source rebuilds every library (the spec hash covers only the config)."""
    import shutil

    import codegen.generate as gen

    copies = []
    for path in gen._GENERATOR_SOURCES:
        shutil.copy(path, tmp_path / path.name)
        copies.append(tmp_path / path.name)
    assert "symbolic.py" in [p.name for p in copies]
    monkeypatch.setattr(gen, "_GENERATOR_SOURCES", tuple(copies))
    gen.build_digest.cache_clear()
    before = gen.build_digest()
    (tmp_path / "symbolic.py").write_text((tmp_path / "symbolic.py").read_text().replace("v0", "v0 ", 1))
    gen.build_digest.cache_clear()
    assert gen.build_digest() != before
    monkeypatch.undo()
    gen.build_digest.cache_clear()


@pytest.mark.parametrize("model,spread", [(m, "sqrt_v") for m in MODELS] + [("ou_fvdm", "flat")])
def test_the_calibration_propagates_the_symbolic_model(model, spread):
    """`sdhl calibrate --model` fits the model the controller compiles: its vectorised moment propagation (mean
    and the Jacobian of the recursion, written by hand for speed) equals an extended-Kalman prediction built on
    the symbolic source's mean and its CasADi Jacobian."""
    import casadi as ca

    from hil_sim.calib_family import HORIZON, Starts, predict

    config = _config(model, spread)
    v = config.vehicle
    rng = np.random.default_rng(11)
    n, K = 300, 4
    p = np.array([22.0, 0.6, 9.0, 1.5, 0.4, 0.3 if model != "paper" else 0.0, 2.0])
    st = Starts(v=rng.uniform(0.5, 30, n), s=rng.uniform(5, 80, n), a=rng.uniform(-2, 2, n),
                v_hv=rng.uniform(0, 30, n), a_hv=rng.uniform(-8, 2, n), V=np.zeros((HORIZON, n)),
                S=np.zeros((HORIZON, n)), pair_index=np.zeros(n, dtype=int), n_total=n)
    names = {"paper": ("v0", "beta", "s_c", "alpha", "sigma0"), "fvdm": ("v0", "beta", "s_c", "alpha", "lam", "sigma0"),
             "ou_fvdm": DRIVER_PARAMS}[model]
    tau_hv = 0.7  # the HV's measured acceleration in the forecast (some HVs stop within the horizon)
    got = predict(model, {**{k: np.array([p[DRIVER_PARAMS.index(k)]]) for k in names}, "tau_hv": np.array([tau_hv])},
                  st, K, v.dt, spread)

    f = symbolic.leader_moments(config)
    P, X = ca.SX.sym("p", 7), ca.SX.sym("x", 4)
    mean, sd = f(P, X)
    if model == "paper":  # the calibration clips the OVM's mean where the tree's branch values lie
        mean = ca.fmin(ca.fmax(mean, v.a_min), v.a_max)
    # the one-step noise is the symbolic source's spread (its variance is what the tree branches on)
    g = ca.Function("g", [P, X], [mean, ca.jacobian(mean, X), sd * sd])
    for i in range(0, n, 7):
        x = np.array([st.v[i], st.s[i], st.a[i], st.v_hv[i]])
        hv = hv_speeds(st.v_hv[i], st.a_hv[i], tau_hv, v.dt, K)
        cov = np.zeros((3, 3))
        for k in range(K):
            m, J, q = (np.array(ca.DM(o)).ravel() for o in g(p, x))
            dv, ds, da = J[0], J[1], J[2]
            F = np.array([[1.0 + v.dt * dv, v.dt * ds, v.dt * da], [-v.dt, 1.0, 0.0], [dv, ds, da]])
            gn = np.array([v.dt, 0.0, 1.0])
            cov = F @ cov @ F.T + q[0] * np.outer(gn, gn)
            x = np.array([max(x[0] + v.dt * m[0], 0.0), x[1] + v.dt * (x[3] - x[0]), m[0], hv[k + 1]])
            assert got.mv[k, 0, i] == pytest.approx(x[0], rel=1e-12, abs=1e-12)
            assert got.ms[k, 0, i] == pytest.approx(x[1], rel=1e-12, abs=1e-12)
            assert [got.pvv[k, 0, i], got.pss[k, 0, i], got.pvs[k, 0, i]] == pytest.approx(
                [cov[0, 0], cov[1, 1], cov[0, 1]], rel=1e-9, abs=1e-14)
