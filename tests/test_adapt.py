"""Online adaptation of the leader model (issue 16): the step's run-time leader-model parameters against the
reference, the compiled estimator against an independent Python implementation, its bounds, freezing, fading,
reset and bad input, and the ``adapt`` switch end to end."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from codegen.generate import hv_gap_var
from codegen.reference import build_tree, node_qp, solve_reference
from sdhl_runtime.adapt import AdaptOptions
from sdhl_runtime.config import SdhlConfig, load_driver_params
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.solver import DRIVER_PARAMS, Controller, driver_vector
from can_dbc import Mode
from sdhl_runtime.state import ControllerInput

from _adapt_reference import Estimator
from _solvers import controller, ensure
from test_controller import STATES

CALIBRATED = load_driver_params("calibrated")
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def leader_input(v: float, a: float, s: float, r: float) -> ControllerInput:
    """Follower 1 at the desired gap behind a leader in state (v, a, radar gap s, range rate r)."""
    return ControllerInput(1, v, 0.0, v, a, 15.0, s, r, v, a, 15.0)


def simulated_leader(n: int, seed: int, tau_r: float = 1.2, sigma: float = 0.25, lam: float = 0.5,
                     dt: float = 0.1, sigma_hv: float = 0.0) -> list[tuple[float, float, float, float]]:
    """A leader following a speed-varying car ahead with OU-relaxed acceleration (not the calibrated driver); the
    car ahead's speed also wanders (a mean-reverting random walk of step sd ``sigma_hv sqrt(dt)``)."""
    rng = np.random.default_rng(seed)
    v, a, s, wander = 12.0, 0.0, 25.0, 0.0
    out = []
    for k in range(n):
        v_front = 12.0 + 4.0 * math.sin(2 * math.pi * k * dt / 40.0) + wander
        if sigma_hv > 0.0:  # (no draw otherwise: the leader's own noise stays the same stream)
            wander = 0.995 * wander + sigma_hv * math.sqrt(dt) * float(rng.standard_normal())
        r = v_front - v
        out.append((v, a, s, r))
        target = 0.08 * (min(s, 40.0) - 1.2 * v) + lam * r
        a = a + dt / tau_r * (target - a) + sigma * math.sqrt(max(v, 0.0) * dt) * float(rng.standard_normal())
        a = min(max(a, -4.0), 2.5)
        s += dt * (v_front - v)
        v = max(v + dt * a, 0.0)
    return out


def test_step_takes_the_leader_model_as_input_and_matches_the_reference():
    """Parameters written at run time give the tree and the plan of a library generated for them."""
    ctrl = controller(CALIBRATED)
    for i, change in enumerate([{"sigma0": 0.6, "tau_r": 0.8}, {"v0": 12.0, "beta": 0.4, "lam": 1.1},
                                {"s_c": 4.0, "alpha": 1.5, "sigma0": 0.05}]):
        ctrl.set_driver(change)
        config = CALIBRATED.with_driver(**change)
        assert ctrl.driver == driver_vector(config.driver)
        for s in STATES[30 * i:30 * i + 30]:
            r = ctrl.step(s)
            assert r.ok, r.status
            tree, ref = ctrl.tree(), build_tree(config, s)
            for name in ("parent", "depth", "prob", "a_leader", "v_leader", "radar_gap"):
                np.testing.assert_allclose(tree[name], getattr(ref, name), rtol=1e-12, atol=1e-12, err_msg=name)
            assert abs(r.u0 - solve_reference(node_qp(config, s)).U[0]) <= 1e-5
    ctrl.set_driver(None)
    assert ctrl.driver == driver_vector(CALIBRATED.driver)


def test_run_time_parameters_change_the_plan_without_a_rebuild():
    ctrl = controller(CALIBRATED)
    s = STATES[5]
    u_default = ctrl.step(s).U
    ctrl.set_driver({"sigma0": 1.5})
    u_wide = ctrl.step(s).U
    ctrl.set_driver(None)
    assert ctrl.step(s).U == u_default
    assert max(abs(x - y) for x, y in zip(u_default, u_wide)) > 1e-3


@pytest.mark.parametrize("change, field", [({"v0": -1.0}, "driver.v0"), ({"sigma0": math.nan}, "driver.sigma0"),
                                           ({"tau_r": 0.0}, "driver.tau_r"), ({"lam": -0.1}, "driver.lam"),
                                           ({"kappa": 1.0}, "driver.kappa")])
def test_bad_run_time_parameters_are_refused_with_the_field(change, field):
    ctrl = controller(CALIBRATED)
    with pytest.raises(ConfigError) as err:
        ctrl.set_driver(change)
    assert err.value.field == field
    assert ctrl.driver == driver_vector(CALIBRATED.driver)


def test_the_compiled_step_refuses_a_bad_leader_model_in_its_input():
    """Whoever fills the input vector (firmware, an estimator): an invalid model is ST_BAD_INPUT, and the
    runtime answers with its bounded fallback, never with a plan from nonsense."""
    from sdhl_runtime.solver import IN_BETA, IN_SIGMA0

    ctrl = controller(CALIBRATED)
    for index, value in ((IN_BETA, 0.0), (IN_SIGMA0, -1.0), (IN_SIGMA0, math.inf)):
        ctrl._in[index] = value
        r = ctrl.step(STATES[0])
        assert r.status == "fallback:bad_input" and ctrl.a_min <= r.u0 <= ctrl.a_max
        ctrl.set_driver(None)
        assert ctrl.step(STATES[0]).ok


def _adaptive(config: SdhlConfig = CALIBRATED, options: AdaptOptions | None = None) -> Controller:
    config = config.with_adapt(True)
    return Controller(config, build_dir=ensure(config.with_adapt(False)), adapt_options=options)


def _prior(ctrl: Controller) -> dict[str, float]:
    return dict(zip(DRIVER_PARAMS, ctrl.default_driver))


MEAN = AdaptOptions(adapt_mean=True)


@pytest.mark.parametrize("model, options, sigma_hv, spread", [
    ("ou_fvdm", AdaptOptions(), 0.35, "sqrt_v"),  # the default: sigma0 alone, with the HV's share of the gap's spread
    ("ou_fvdm", AdaptOptions(), 0.0, "sqrt_v"),  # without it
    ("ou_fvdm", MEAN, 0.35, "sqrt_v"),  # the mean dynamics and sigma0
    ("ou_fvdm", AdaptOptions(memory_s=5.0, fade_s=20.0, prior_samples=3.0, z2_cap=4.0, adapt_mean=True), 1.0,
     "sqrt_v"),
    ("fvdm", MEAN, 0.35, "sqrt_v"),
    ("paper", MEAN, 0.0, "sqrt_v"),
    # the flat spread: the regression's weights, and (v_min below the ramp's 1 m/s) the ramp
    ("ou_fvdm", MEAN, 0.35, "flat"),
    ("ou_fvdm", AdaptOptions(adapt_mean=True, v_min=0.3), 0.35, "flat"),
])
def test_compiled_estimator_equals_the_independent_reference(model, options, sigma_hv, spread):
    config = CALIBRATED.with_driver(model=model, sigma_hv=sigma_hv) if model != "paper" else CALIBRATED.with_driver(
        model="paper", lam=0.0, sigma_hv=sigma_hv)
    config = config.with_driver(spread=spread)
    ctrl = _adaptive(config, options)
    ref = Estimator(model, _prior(ctrl), opt=options, hv_gap_var=hv_gap_var(config), spread=spread)
    samples = simulated_leader(900, seed=4)
    # a standstill stretch and a gap in the samples are part of the sequence
    samples[300:360] = [(0.0, 0.0, 4.0, 0.0)] * 60
    if spread == "flat":  # a crawl below the ramp's 1 m/s, accelerating and braking (informative samples)
        samples[400:460] = [(0.6 + 0.3 * math.sin(i / 3.0), 0.3 * math.cos(i / 3.0), 5.0, 0.1) for i in range(60)]
    worst, previous = 0.0, None
    for k, x in enumerate(samples):
        if k == 600:
            ctrl.interrupt()
            ref.interrupt()
            previous = None
        r = ctrl.step(leader_input(*x))
        assert r.ok, r.status
        p = ref.update(x, previous)
        previous = r.prediction
        got = dict(zip(DRIVER_PARAMS, ctrl.driver))
        worst = max(worst, max(abs(got[n] - p[n]) / max(abs(p[n]), 1e-9) for n in DRIVER_PARAMS))
        if ref.ring:
            np.testing.assert_allclose(ctrl.estimator.state()["forecast"], ref.ring[-1], rtol=1e-9, atol=1e-12)
    assert worst <= 1e-9
    st = ctrl.estimator.state()
    assert (st["updates"], st["frozen"], st["scored"]) == (ref.updates, ref.frozen, ref.scored)
    assert st["scored"] > 500 and (st["frozen"] >= 59 or not options.adapt_mean)


def test_estimates_stay_within_their_bounds_on_wild_input():
    """Whatever the leader does (a glitching, jumping, saturated record), every parameter stays in range."""
    opt = AdaptOptions(memory_s=3.0, adapt_mean=True)
    ctrl = _adaptive(options=opt)
    rng = np.random.default_rng(0)
    for _ in range(3000):
        x = (float(rng.uniform(0, 40)), float(rng.uniform(-9, 5)), float(rng.uniform(0.5, 200)),
             float(rng.uniform(-10, 10)))
        r = ctrl.step(leader_input(*x))
        p = dict(zip(DRIVER_PARAMS, ctrl.driver))
        for name in ("v0", "beta", "lam", "tau_r", "sigma0"):
            lo, hi = getattr(opt, name)
            assert lo <= p[name] <= hi, (name, p[name])
        assert (p["s_c"], p["alpha"]) == (_prior(ctrl)["s_c"], _prior(ctrl)["alpha"])
        assert ctrl.a_min <= r.u0 <= ctrl.a_max


def test_learns_a_noisier_driver_and_forgets_it_after_a_reset():
    ctrl = _adaptive()
    prior = _prior(ctrl)
    for x in simulated_leader(1200, seed=1, sigma=0.6):
        ctrl.step(leader_input(*x))
    learnt = dict(zip(DRIVER_PARAMS, ctrl.driver))
    assert learnt["sigma0"] > 2.0 * prior["sigma0"]
    ctrl.reset_adaptation()
    assert ctrl.driver == ctrl.default_driver
    assert ctrl.estimator.state()["updates"] == 0


def test_the_hvs_own_motion_is_not_learnt_as_the_drivers_noise():
    """Behind a car whose speed wanders, the gap's 1 s errors carry that car's motion. With ``sigma_hv`` in the
    prediction the estimator scores sigma0 on the leader's speed alone and learns about the driver's own noise;
    without it, the HV's motion is blamed on the driver."""
    samples = simulated_leader(1500, seed=6, sigma=0.15, sigma_hv=0.8)
    learnt = {}
    for sigma_hv in (0.0, 0.8):
        ctrl = _adaptive(CALIBRATED.with_driver(sigma_hv=sigma_hv))
        for x in samples:
            assert ctrl.step(leader_input(*x)).ok
        learnt[sigma_hv] = dict(zip(DRIVER_PARAMS, ctrl.driver))["sigma0"]
    # (measured: 0.53 without, 0.18 with; the rest above the simulated 0.15 is the calibrated mean's mismatch)
    assert learnt[0.8] < 0.5 * learnt[0.0] and learnt[0.8] < 1.5 * 0.15, learnt


def test_frozen_at_standstill_and_constant_speed_then_fades_to_the_prior():
    ctrl = _adaptive(options=MEAN)  # fade_s 300 s
    prior = _prior(ctrl)
    for x in simulated_leader(900, seed=2, sigma=0.6):
        ctrl.step(leader_input(*x))
    ctrl.step(leader_input(0.0, 0.0, 3.0, 0.0))  # (the transition into it is still a sample of the dynamics)
    before = dict(zip(DRIVER_PARAMS, ctrl.driver))
    state = ctrl.estimator.state()
    # 1 s at standstill: nothing is learnt, the estimate hardly moves (0.3 % of the information fades)
    for _ in range(10):
        ctrl.step(leader_input(0.0, 0.0, 3.0, 0.0))
    held = dict(zip(DRIVER_PARAMS, ctrl.driver))
    assert ctrl.estimator.state()["updates"] == state["updates"]
    for name in ("v0", "beta", "lam", "tau_r"):
        assert abs(held[name] - before[name]) <= 0.01 * abs(before[name] - prior[name]) + 1e-12, name
    # constant speed: no excitation, the same
    for _ in range(10):
        ctrl.step(leader_input(20.0, 0.0, 40.0, 0.0))
    assert ctrl.estimator.state()["updates"] == state["updates"]
    # an hour without information: back at the prior (forecasts from standstill are not scored either)
    for _ in range(36000):
        ctrl.step(leader_input(0.0, 0.0, 3.0, 0.0))
    faded = dict(zip(DRIVER_PARAMS, ctrl.driver))
    for name in DRIVER_PARAMS:
        assert faded[name] == pytest.approx(prior[name], rel=0.02), name


def test_adapt_off_is_the_generated_model_exactly():
    plain, off = controller(CALIBRATED), Controller(CALIBRATED, build_dir=ensure(CALIBRATED))
    assert off.estimator is None
    for x in simulated_leader(200, seed=3):
        s = leader_input(*x)
        assert plain.step(s).U == off.step(s).U
        assert off.driver == off.default_driver


def test_adapt_is_outside_the_spec_hash_and_parsed_from_params(tmp_path):
    from sdhl_runtime.config import spec_hash

    assert spec_hash(CALIBRATED) == spec_hash(CALIBRATED.with_adapt(True))
    f = tmp_path / "p.json"
    f.write_text('{"driver": {"model": "ou_fvdm"}, "adapt": "on"}')
    assert load_driver_params(f).adapt is True
    f.write_text('{"driver": {}, "adapt": {"mode": "on", "memory_s": 10, "adapt_mean": true, "tau_r": [1, 5]}}')
    cfg = load_driver_params(f)
    assert cfg.adapt and cfg.adapt_options == AdaptOptions(memory_s=10, adapt_mean=True, tau_r=(1.0, 5.0))
    assert spec_hash(cfg) == spec_hash(SdhlConfig())  # the options are run-time too
    for bad, field in (('{"mode": "on", "memroy_s": 1}', "adapt.memroy_s"), ('{"mode": "on", "memory_s": -1}',
                                                                            "adapt.memory_s"),
                       ('{"mode": "maybe"}', "adapt.mode"), ('{"adapt_mean": 1}', "adapt.adapt_mean")):
        f.write_text('{"driver": {}, "adapt": %s}' % bad)
        with pytest.raises(ConfigError) as err:
            load_driver_params(f)
        assert err.value.field == field
    f.write_text('{"driver": {}, "adapt": "maybe"}')
    with pytest.raises(ConfigError) as err:
        load_driver_params(f)
    assert err.value.field == "adapt"


def test_bad_options_are_refused():
    with pytest.raises(ConfigError):
        AdaptOptions(memory_s=-1.0)
    with pytest.raises(ConfigError):
        AdaptOptions(tau_r=(2.0, 1.0))
    with pytest.raises(ConfigError):
        AdaptOptions(sigma0=(math.nan, 1.0))


def test_non_finite_leader_sample_is_a_gap_not_a_lesson():
    ctrl = _adaptive()
    for x in simulated_leader(300, seed=5):
        ctrl.step(leader_input(*x))
    before = ctrl.driver
    from sdhl_runtime.solver import IN_AL

    ctrl._in[IN_AL] = math.nan
    assert ctrl.estimator.update() == -1
    assert ctrl.driver == before


@pytest.mark.skipif(not (DATA / "ngsim_i80_precise_pairs.csv").exists(), reason="needs ../shared/data")
@pytest.mark.parametrize("options", [AdaptOptions(), MEAN], ids=["sigma0", "mean"])
def test_on_a_recorded_driver_the_estimator_equals_the_reference(options):
    from hil_sim.calib_data import load_pairs

    p = load_pairs([DATA / "ngsim_i80_precise_pairs.csv"], [50])[0]
    ctrl = _adaptive(options=options)
    ref = Estimator("ou_fvdm", _prior(ctrl), opt=options, hv_gap_var=hv_gap_var(CALIBRATED))
    previous = None
    for k in range(p.n):
        x = (p.v_follower[k], p.a_follower[k], p.gap[k], p.v_leader[k] - p.v_follower[k])
        r = ctrl.step(leader_input(*x))
        want = ref.update(x, previous)
        previous = r.prediction
        got = dict(zip(DRIVER_PARAMS, ctrl.driver))
        for name in DRIVER_PARAMS:
            assert got[name] == pytest.approx(want[name], rel=1e-9), (k, name)


@pytest.mark.parametrize("config", [CALIBRATED, SdhlConfig(), CALIBRATED.with_controller("baseline"),
                                    CALIBRATED.with_driver(sigma_hv=0.0), SdhlConfig().with_driver(sigma_hv=0.5),
                                    CALIBRATED.with_driver(tau_hv=1.5)],
                         ids=["calibrated", "paper", "baseline", "calibrated-without-hv", "paper-with-hv",
                              "calibrated-hv-accel"])
def test_the_steps_leader_prediction_equals_the_tree_mixture_reference(config):
    """INFO_PRED_*: the tree's leader 1 s ahead, computed in the step, against hil_sim.metrics.tree_prediction on
    the tree the step returns (with ``tau_hv``, behind HVs that brake, to a stop too, or speed up)."""
    from hil_sim.metrics import tree_prediction
    from sdhl_runtime.driver_model import hv_speeds

    ctrl = controller(config)
    dt, tau_hv = config.vehicle.dt, config.driver.tau_hv
    for i, s in enumerate([*STATES[:120], leader_input(0.0, 0.0, 3.0, 0.0), leader_input(8.0, -4.0, 6.0, -3.0)]):
        if tau_hv > 0:
            s = dataclasses.replace(s, hv_accel=(-9.0, -3.0, 0.0, 2.0)[i % 4])
        r = ctrl.step(s)
        v_hv = s.v_leader + s.leader_range_rate
        mv, sv, mg, sg, _ = tree_prediction(ctrl.tree(), 10, dt, v_hv, s.a_leader, hv_gap_var=hv_gap_var(config),
                                            hv_speeds=hv_speeds(v_hv, s.hv_accel, tau_hv, dt, 10))
        # (a point mass: both spreads are rounding noise, far below the scores' 0.01 floor)
        np.testing.assert_allclose(r.prediction, (mv, sv, mg, sg), rtol=1e-9, atol=1e-7)


def test_the_node_breaks_the_sample_sequence_over_a_gap_and_resets_for_a_new_leader():
    """A period without a step is a gap for the estimator (no transition is paired across it); a leader silent
    for node.ADAPT_RESET_S is taken to be a new one and the estimate starts from the prior again."""
    from sdhl_runtime import ControllerNode
    from sdhl_runtime.node import ADAPT_RESET_S

    from test_node import PERIOD, Platoon, feed

    config = SdhlConfig().with_adapt(True)
    node = ControllerNode(follower_index=1, controller=Controller(config, build_dir=ensure(SdhlConfig()),
                                                                  adapt_options=MEAN))
    est = node.controller.estimator

    def transitions() -> int:
        st = est.state()
        return st["updates"] + st["frozen"]

    p = Platoon(1)
    n = 0
    for n in range(30):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    assert transitions() == 29  # 30 samples, 29 transitions
    silent = round(ADAPT_RESET_S * 1e9 / PERIOD)
    for n in range(30, 30 + silent // 2):  # the leader falls silent for half the reset time: ACC, no steps
        feed(node, p.ego(), n * PERIOD)
        node.tick(n * PERIOD)
    assert node.mode == Mode.ACC
    before = transitions()  # (29 plus the steps on the last frames while they were still fresh)
    for n in range(30 + silent // 2, 33 + silent // 2):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    assert node.mode == Mode.SDHL
    # back after the gap: the first sample starts a new sequence (3 samples give 2 transitions, not 3)
    assert transitions() == before + 2
    start = n + 1
    for n in range(start, start + silent + 2):  # now silent for longer than the reset time
        feed(node, p.ego(), n * PERIOD)
        node.tick(n * PERIOD)
    assert transitions() == 0 and node.controller.driver == node.controller.default_driver


# -- spliced records and the on/off comparison ------------------------------------------------------------------

NGSIM = DATA / "ngsim_i80_precise_pairs.csv"


@pytest.mark.skipif(not NGSIM.exists(), reason="needs ../shared/data")
def test_a_spliced_record_joins_two_drivers_smoothly_and_consistently():
    from hil_sim.calib_data import load_pairs
    from hil_sim.replay import splice_windows

    a, b = load_pairs([NGSIM], [60, 95])
    w = splice_windows(a, b, at=40.0, total=120.0)
    assert w.splice == (95, 40.0) and w.source == "spliced"
    na = round(40.0 / w.dt)
    v, vf, g, acc = (np.asarray(x) for x in (w.v_lead, w.v_front, w.gap, w.a_lead))
    # the first driver exactly, up to the change
    np.testing.assert_array_equal(v[:na + 1], a.v_follower[:na + 1])
    np.testing.assert_array_equal(g[:na + 1], a.gap[:na + 1])
    # no jump at the joint bigger than the records' own steps, and the gap integrates the speed difference
    # after it as well as the records do before it
    step = float(np.max(np.abs(np.diff(a.v_follower))))
    assert abs(v[na + 1] - v[na]) <= max(step, 0.2)
    def residual(g, v, vf) -> float:  # how far the gap's steps are from the trapezoid of the speed difference
        d = np.asarray(vf) - np.asarray(v)
        return float(np.max(np.abs(np.diff(g) - 0.5 * w.dt * (d[:-1] + d[1:]))))
    own = max(residual(a.gap, a.v_follower, a.v_leader), residual(b.gap, b.v_follower, b.v_leader))
    assert residual(g[na:], v[na:], vf[na:]) <= own + 0.01
    # the broadcast acceleration carries the blend: it agrees with the speed's derivative as well as before
    def mismatch(acc, v) -> float:
        return float(np.max(np.abs(np.asarray(acc)[2:-2] - np.gradient(np.asarray(v), w.dt)[2:-2])))
    own = max(mismatch(a.a_follower, a.v_follower), mismatch(b.a_follower, b.v_follower))
    assert mismatch(acc[na:], v[na:]) <= own + 0.05
    assert len(v) <= round(120.0 / w.dt) + 1


@pytest.mark.skipif(not NGSIM.exists(), reason="needs ../shared/data")
def test_evaluate_adapt_both_compares_on_and_off_on_real_and_spliced_records(tmp_path):
    import json
    import subprocess
    import sys

    sdhl = str(Path(sys.executable).with_name("sdhl"))
    out = tmp_path / "ev"
    proc = subprocess.run([sdhl, "evaluate", "--grid", "human", "--data", str(NGSIM), "--pairs", "95",
                           "--splice", "60:95", "--splice-at", "40", "--duration", "90", "--driver-params",
                           "calibrated", "--adapt", "both", "--tree-sizes", "50", "--no-progress", "--out", str(out),
                           "--json"], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1],
                          timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    doc = json.loads((out / "adaptation.json").read_text())
    assert summary["windows"] == doc["windows"] == 2
    assert doc["splice"]["windows"] == 1 and doc["splice"]["cells"] == ["human_p60x95_t0"]
    # the baseline ran once: the adaptive campaign reused its records
    on_metrics = json.loads((out / "adapt-on" / "metrics.json").read_text())
    assert on_metrics["campaign"]["adapt"] == "on"
    assert (out / "adapt-on" / "runs" / "human_p95_t0__baseline__s0000.json").exists()
    rec_off = json.loads((out / "adapt-off" / "runs" / "human_p95_t0__sdhl__s0000.json").read_text())
    rec_on = json.loads((out / "adapt-on" / "runs" / "human_p95_t0__sdhl__s0000.json").read_text())
    assert rec_off["fingerprint"] != rec_on["fingerprint"]
    assert rec_off["metrics"]["adaptation"] == [None, None]
    assert rec_on["metrics"]["adaptation"][0]["scored"] > 100
    # the estimated sigma0 is the one the run's trees were grown with, second by second
    series = rec_on["metrics"]["prediction"]["adaptation_series"]
    assert len(series["t"]) > 30 and len(set(series["sigma0"])) > 10
    # the bins add up to the run's scored steps, and the report says the same numbers
    ot = rec_on["metrics"]["prediction"]["over_time"]
    assert sum(ot["v_leader"]["n"]) == rec_on["metrics"]["prediction"]["scored_steps"]
    md = (out / "adaptation.md").read_text()
    assert f"{doc['prediction_after']['all']['on']['nll']:.3f}" in md
    assert (out / "fig_adaptation.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, field", [
    (["--grid", "human", "--splice", "2-3"], "--splice"),
    (["--grid", "human", "--splice", "3:3"], "--splice"),
    (["--grid", "paper", "--adapt", "both"], "--adapt"),
    (["--grid", "paper", "--splice", "2:3"], "--splice"),
    (["--grid", "human", "--splice", "2:3", "--splice-at", "nan"], "--splice-at"),
])
def test_bad_adaptation_arguments_are_one_line_errors(args, field, tmp_path):
    import subprocess
    import sys

    sdhl = str(Path(sys.executable).with_name("sdhl"))
    proc = subprocess.run([sdhl, "evaluate", *args, "--out", str(tmp_path / "o")], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[1], timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in proc.stderr


def test_adaptation_over_the_paper_branching_is_warned_about(tmp_path, capsys):
    """Adaptation is validated with Gauss-Hermite branching only: over Table 2's fixed intervals the CLI says so in
    one line (it brings SDHL to about 3 m in the hard grid's stop-and-go; docs/adaptation.md). The calibrated file,
    or adaptation off, is silent."""
    import argparse

    from sdhl_runtime.cli.common import ADAPT_PAPER_WARNING, config_from_args

    def stderr(**kw: object) -> str:
        config_from_args(argparse.Namespace(**kw))
        return capsys.readouterr().err

    assert stderr(driver_params=None, adapt="on") == f"sdhl: {ADAPT_PAPER_WARNING}\n"
    params = tmp_path / "p.json"
    params.write_text('{"driver": {}, "adapt": "on"}')
    assert ADAPT_PAPER_WARNING in stderr(driver_params=params, adapt=None)
    assert stderr(driver_params=params, adapt="off") == ""
    assert stderr(driver_params="calibrated", adapt="on") == ""
    assert stderr(driver_params=None, adapt=None) == ""
