"""``sdhl evaluate --grid hard`` (issue 13): the scenario catalogue, the cut-in radar target, the scripted leader, and a
small campaign through the CLI with its JSON contract and report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil_sim import hard
from hil_sim.hard import SCENARIOS, CutIn, HardCell, ScriptedLeader, hard_cells
from hil_sim.world import FollowerSensors
from sdhl_runtime.config import SdhlConfig

from _solvers import ROOT, ensure

SDHL = str(Path(sys.executable).with_name("sdhl"))
CELLS = "hard_hv_stop_v30_a9_on,hard_hv_stop_v30_a9_off"


@pytest.fixture(scope="module")
def build_dir() -> Path:
    ensure(SdhlConfig(controller="baseline"))
    return ensure(SdhlConfig())


def test_every_scenario_of_the_issue_is_in_the_grid_with_the_layer_on_and_off() -> None:
    names = {s.name for s in SCENARIOS}
    for needed in ("hv_stop_v17_a8", "hv_stop_v17_a9", "hv_stop_v30_a8", "hv_stop_v30_a9", "late_brake_r1",
                   "late_brake_r1.5", "cutin_f1_g5", "cutin_f1_g10", "cutin_f2_g7", "frame_loss_d1",
                   "frame_loss_d3", "stop_and_go", "lag08_case2"):
        assert needed in names
    cells = hard_cells()
    ids = [c.id for c in cells]
    assert len(ids) == len(set(ids)) == 2 * len(SCENARIOS)
    for s in SCENARIOS:
        pair = [c for c in cells if c.scenario == s.name]
        assert sorted(c.safety for c in pair) == [False, True]
    cell = HardCell("hard", scenario="hv_stop_v30_a9", safety=False)
    assert cell.describe()["safety"] == "off" and cell.describe()["case"] == "hard"
    assert cell.fingerprint_data() != HardCell("hard", scenario="hv_stop_v30_a9").fingerprint_data()


def test_scenario_details_hold_what_they_say() -> None:
    cfg, settle = SdhlConfig(), 10.0
    cell = next(c for c in hard_cells(["hv_stop_v30_a9"]) if c.safety)
    duration = cell.natural_duration(settle)
    hv = cell.profile(duration, settle)
    assert hv.initial_speed == 30.0 and hv.speed(duration) == 0.0 and hv.accel(settle + 0.1) == -9.0
    extra = cell.sil_extras(3, settle, duration, cfg)
    assert extra["safety"] is True and extra["leader_gap"] == pytest.approx(30.0 * 1.0 + 6.0)

    class _World:
        leader = None

    w = _World()
    extra["world_hook"](w)
    lead = w.leader
    assert isinstance(lead, ScriptedLeader)
    speeds, reported = [lead.speed], []
    for _ in range(round(duration / cfg.vehicle.dt)):
        lead.step(0.0)
        speeds.append(lead.speed)
        reported.append(lead.accel)
    # the IMU's report is the mean acceleration of the last step, also in the step the brake starts between two
    # samples (it was the value at the step's start: 0 while the speed fell by 0.5 m/s, a plausibility rejection)
    means = np.diff(speeds) / cfg.vehicle.dt
    assert np.allclose(reported, np.where(np.asarray(speeds[1:]) > 0.0, means, 0.0), atol=1e-9)
    onset = int(np.flatnonzero(means < 0)[0])
    assert -9.0 < reported[onset] < 0.0 or reported[onset] == pytest.approx(-9.0)
    speeds = speeds[1:]
    react = (np.flatnonzero(np.diff(speeds) < 0)[0]) * cfg.vehicle.dt - settle
    assert 0.6 - 0.11 <= react <= 1.0 + 0.11  # the drawn reaction time
    assert speeds[-1] == 0.0 and min(np.diff(speeds)) / cfg.vehicle.dt >= -9.0 - 1e-9
    late = next(c for c in hard_cells(["late_brake_r1.5"]) if not c.safety)
    assert late.sil_extras(0, settle, late.natural_duration(settle), cfg)["safety"] is False
    lossy = next(c for c in hard_cells(["frame_loss_d3"]) if c.safety)
    sched = lossy.sil_extras(0, settle, lossy.natural_duration(settle), cfg)["faults"]
    (f,) = sched.faults
    assert f.kind == "drop" and f.end - f.start == pytest.approx(3.0) and f.matches("LeaderState")
    lag = next(c for c in hard_cells(["lag08_case2"]) if c.safety)
    assert lag.sil_extras(0, settle, 40.0, cfg)["plant_tau_a"] == 0.8


def test_cut_in_car_replaces_the_radar_target_and_is_tracked() -> None:
    cut = CutIn(k=1, t_c=10.0, gap=5.0, speed=12.0, length=4.5)
    before = FollowerSensors(position=100.0, speed=17.0, accel=0.0, radar_gap=15.0, radar_range_rate=0.0)
    assert cut(9.9, 1, before) is before  # nothing before the cut-in
    assert cut(10.0, 2, before) is before  # nor for another follower
    seen = cut(10.0, 1, before)
    assert seen.radar_gap == pytest.approx(5.0) and seen.radar_range_rate == pytest.approx(-5.0)
    later = FollowerSensors(position=100.0 + 17.0, speed=17.0, accel=0.0, radar_gap=15.0, radar_range_rate=0.0)
    seen = cut(11.0, 1, later)  # 1 s later: the follower gained 5 m
    assert seen.radar_gap == pytest.approx(0.0) and cut.gaps[-1] == pytest.approx(0.0)
    metrics = {"min_gap": [15.0, 15.0], "min_ps": [1.0, 1.0], "max_inverse_ttc": [0.0, 0.0],
               "collisions": [0, 0], "collisions_detail": []}
    hard._merge_cutin(metrics, cut, 10.0)
    assert metrics["min_gap"][0] == pytest.approx(0.0) and metrics["collisions"] == [1, 0]
    assert metrics["collisions_detail"] == [{"t": 11.0, "front": "cutin", "rear": 2}]


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([SDHL, "evaluate", *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)


def test_small_hard_campaign_through_the_cli(build_dir: Path, tmp_path: Path) -> None:
    """Two cells (the 30 m/s, -9 m/s^2 emergency stop with the layer on and off), one seed, both controllers."""
    out = tmp_path / "hard"
    proc = run_cli("--grid", "hard", "--cells", CELLS, "--seeds", "1", "--out", str(out), "--build-dir",
                   str(build_dir), "--no-progress", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["runs_planned"] == summary["runs_finished"] == 4 and summary["runs_failed"] == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["campaign"]["grid"] == "hard" and set(doc) >= {"campaign", "runs", "aggregate", "checks"}
    by = {(r["controller"], r["safety"]): r for r in doc["runs"]}
    assert set(by) == {(c, s) for c in ("sdhl", "baseline") for s in ("on", "off")}
    for (_ctrl, safety), r in by.items():
        assert {"case", "accel", "range", "controller", "seed", "scenario", "safety", "metrics"} <= set(r)
        m = r["metrics"]
        for key in ("collisions", "min_gap", "accel_range", "min_ps", "fft_mean_magnitude", "oscillation_transfer",
                    "min_ttc", "peak_decel", "safety_interventions", "safety_min_slack", "final_standstill_gap"):
            assert key in m, key
        hits = [c for c in m["collisions_detail"] if c["rear"] >= 2]
        if safety == "on":
            assert hits == [] and min(m["min_gap"]) >= 2.0 - 1e-6 and min(m["safety_interventions"]) > 0
            assert max(m["peak_decel"]) > 5.0 and m["commands_out_of_bounds"] == 0
            # the stop ends >= d0 as the node reads it, so no standstill step is counted uncertified (issue 13)
            assert min(m["final_standstill_gap"]) >= 2.005 and m["safety_uncertified_steps"] == [0, 0]
        else:
            assert hits and m["safety_interventions"] == [0, 0] and max(m["peak_decel"]) <= 5.0 + 1e-6
    rows = {(r["controller"], r["safety"]): r for r in summary["hard"]}
    assert rows[("sdhl", "off")]["collided"] == 1 and rows[("sdhl", "on")]["collided"] == 0
    report = (out / "report.md").read_text()
    assert "| hv_stop_v30_a9 | sdhl | on |" in report and "| hv_stop_v30_a9 | baseline | off |" in report
    assert "With the layer **off**: hv_stop_v30_a9 (baseline); hv_stop_v30_a9 (sdhl)." in report
    assert "With the layer **on**: none." in report


def test_a_lag_first_seen_in_the_emergency_still_stops_at_least_d0_behind(build_dir: Path, tmp_path: Path) -> None:
    """The 0.8 s actuator (the model's 0.4 s) first excited by the emergency stop itself: the first hard step
    identifies the lag, and both controllers stand >= d0 behind (they stood 1.5-1.8 m behind before)."""
    out = tmp_path / "lag"
    proc = run_cli("--grid", "hard", "--cells", "hard_lag08_hv_stop_v17_a8_on", "--seeds", "1", "--out", str(out),
                   "--build-dir", str(build_dir), "--no-progress", "--json")
    assert proc.returncode == 0, proc.stderr
    for r in json.loads((out / "metrics.json").read_text())["runs"]:
        m = r["metrics"]
        assert min(m["final_standstill_gap"]) >= 2.0, (r["controller"], m["final_standstill_gap"])
        assert min(m["safety_assumed_lag"]) > 0.8


def test_a_hard_brake_met_before_the_lag_is_seen_stops_behind_even_with_v2v_lost_at_its_onset(
        build_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Seed 5 of the same cell, with the leader's frames lost for 0.2 s as it starts to brake (a drop at its onset,
    10.7 s): the baseline answers the radar with mild commands, which the model's 0.4 s certifies, and only then
    its V2V-informed -5, before the lag is identified. Without the unverified-lag rule and the match rule its
    follower 1 hits the stopped leader; the unverified-lag rule (the radar's slope triggers it), or the match rule
    (docs/safety.md, "Braking with the predecessor"), each closes it on its own. (The hard grid's seed 5 lost the
    frame by itself until the scripted leader reported its acceleration one step late, which the followers'
    plausibility check rejected; HARD_VERSION 4.)"""
    from hil_sim.campaigns import evaluate as ev
    from hil_sim.harness.faults import schedule_from_mapping
    from sdhl_runtime.safety import SafetyParams

    plain = HardCell.sil_extras

    def with_drop(self: HardCell, seed: int, settle: float, duration: float, config: SdhlConfig) -> dict:
        out = plain(self, seed, settle, duration, config)
        out["faults"] = schedule_from_mapping({"name": "onset_loss", "faults": [
            {"kind": "drop", "messages": ["Leader*"], "start": 10.65, "end": 10.85}]}, source="onset_loss")
        return out

    monkeypatch.setattr(HardCell, "sil_extras", with_drop)
    config = SdhlConfig()
    settings = ev.Settings(config=config, build_dir=str(build_dir.resolve()),
                           solver_digests=ev.solver_digests(config, build_dir))
    spec = ev.RunSpec(HardCell("hard", scenario="lag08_hv_stop_v17_a8", safety=True), "baseline", 5)
    m = ev.execute_run(spec, settings)["metrics"]
    assert m["collisions"] == [0, 0] and min(m["final_standstill_gap"]) >= 2.0, m["final_standstill_gap"]
    assert m["safety_unverified_lag_steps"][0] > 0 and min(m["safety_assumed_lag"]) > 0.8
    base = SafetyParams.from_config

    def without(**rules: object) -> dict:
        monkeypatch.setattr(SafetyParams, "from_config", classmethod(
            lambda cls, config=None, **kw: base(config, **{**kw, **rules})))
        return ev.execute_run(spec, settings)["metrics"]

    # the rule alone (the match rule off, as the layer was when this run collided)
    off = without(unverified_lag=config.vehicle.tau_a, match=False)
    assert off["safety_unverified_lag_steps"] == [0, 0] and off["collisions"][0] == 1
    assert without(match=False)["collisions"] == [0, 0]
    # braking with the predecessor, once the radar shows the brake, closes it as well: defence in depth
    matched = without(unverified_lag=config.vehicle.tau_a)
    assert matched["collisions"] == [0, 0] and matched["safety_unverified_lag_steps"] == [0, 0]


def test_braking_with_the_predecessor_keeps_the_gap_and_the_ttc_in_the_30_m_s_stop(
        build_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The HV stops from 30 m/s at -8 m/s^2. The certificate alone lets both controllers brake at the comfort -5
    and then rides its bound to rest d0 behind, where TTC dips to sqrt(2 d0 / A), about 0.7 s. The match rule
    brakes with the predecessor from the start: both followers of both controllers keep metres of the gap, and
    SDHL's min TTC is no longer below the baseline's (docs/safety.md, "Braking with the predecessor")."""
    from hil_sim.campaigns import evaluate as ev
    from sdhl_runtime.safety import SafetyParams

    config = SdhlConfig()
    settings = ev.Settings(config=config, build_dir=str(build_dir.resolve()),
                           solver_digests=ev.solver_digests(config, build_dir))
    cell = HardCell("hard", scenario="hv_stop_v30_a8", safety=True)

    def runs() -> dict[str, dict]:
        return {c: ev.execute_run(ev.RunSpec(cell, c, 0), settings)["metrics"] for c in ("sdhl", "baseline")}

    on = runs()
    base = SafetyParams.from_config
    monkeypatch.setattr(SafetyParams, "from_config", classmethod(
        lambda cls, config=None, **kw: base(config, **{**kw, "match": False})))
    off = runs()
    for ctrl in ("sdhl", "baseline"):
        m, b = on[ctrl], off[ctrl]
        assert m["collisions"] == b["collisions"] == [0, 0]
        assert sum(r.get("match", 0) for r in m["safety_reasons"]) > 0
        assert sum(r.get("match", 0) for r in b["safety_reasons"]) == 0
        # the certificate's ride to d0 (and centimetres) against a kept gap
        assert max(b["final_standstill_gap"]) <= 2.05 and min(m["final_standstill_gap"]) >= 2.3
        assert min(b["min_ttc"]) < 0.8 and min(m["min_ttc"]) >= min(b["min_ttc"]) + 0.3
    assert min(on["sdhl"]["min_ttc"]) >= min(on["baseline"]["min_ttc"])


def test_unknown_hard_cell_exits_2(tmp_path: Path, build_dir: Path) -> None:
    proc = run_cli("--grid", "hard", "--cells", "hard_nope_on", "--out", str(tmp_path / "x"), "--build-dir",
                   str(build_dir), "--no-progress")
    assert proc.returncode == 2 and "--cells" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_warm_up_scenario_slows_and_recovers_before_the_stop() -> None:
    """The lag-0.8 stop with the actuator seen working first: HV and leader slow by 2 m/s at -1 m/s^2 and back
    during the settle (the actuator monitor's excitation), then the same -8 m/s^2 stop as without it."""
    cfg, settle = SdhlConfig(), 10.0
    seen = next(c for c in hard_cells(["lag08_seen_hv_stop_v17_a8"]) if c.safety)
    plain = next(c for c in hard_cells(["lag08_hv_stop_v17_a8"]) if c.safety)
    duration = seen.natural_duration(settle)
    hv, hv_plain = seen.profile(duration, settle), plain.profile(duration, settle)
    assert hv.speed(4.0) == pytest.approx(15.0) and hv.speed(6.0) == pytest.approx(17.0)
    assert hv_plain.speed(4.0) == 17.0
    for t in (settle, settle + 1.0, duration):
        assert hv.speed(t) == pytest.approx(hv_plain.speed(t))
    extra = seen.sil_extras(1, settle, duration, cfg)
    assert extra["plant_tau_a"] == 0.8

    class _World:
        leader = None

    w = _World()
    extra["world_hook"](w)
    speeds = []
    for _ in range(round(duration / cfg.vehicle.dt)):
        w.leader.step(0.0)
        speeds.append(w.leader.speed)
    assert min(speeds[:60]) == pytest.approx(15.0, abs=0.11) and speeds[75] == pytest.approx(17.0)
    assert speeds[-1] == 0.0
    assert seen.fingerprint_data() != plain.fingerprint_data()


def test_min_ttc_scalar_is_the_lower_follower_and_ignores_a_gap_that_never_closed() -> None:
    from hil_sim.evaluate import scalars

    assert scalars({"min_ttc": [2.5, 0.7]})["min_ttc.min"] == 0.7
    assert scalars({"min_ttc": [None, 1.9]})["min_ttc.min"] == 1.9
    assert scalars({"min_ttc": [None, None]})["min_ttc.min"] is None
    assert scalars({"min_ttc": [0.0, 3.0]})["min_ttc.min"] == 0.0  # a contact


def _ttc_doc(pairs: dict[tuple[str, str], tuple[list[float], list[float]]]) -> dict:
    """A campaign document whose aggregate holds the hard cells' min TTC per controller and paired."""
    from hil_sim.eval_stats import mean_ci, paired_difference

    agg = []
    for (scenario, safety), (s, b) in pairs.items():
        base = {"cell": f"hard_{scenario}_{safety}", "case": "hard", "scenario": scenario, "safety": safety}
        agg.append({**base, "controller": "sdhl", "metrics": {"min_ttc.min": mean_ci(s)}})
        agg.append({**base, "controller": "baseline", "metrics": {"min_ttc.min": mean_ci(b)}})
        agg.append({**base, "controller": "sdhl-baseline", "paired": {"min_ttc.min": paired_difference(s, b)}})
    return {"campaign": {"seeds": 3}, "runs": [], "aggregate": agg}


def test_paired_min_ttc_says_where_sdhl_is_below_the_baseline() -> None:
    doc = _ttc_doc({
        ("hv_stop_v17_a8", "on"): ([0.60, 0.62, 0.61], [0.70, 0.73, 0.71]),  # consistently lower: below
        ("hv_stop_v17_a8", "off"): ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ("frame_loss_d1", "on"): ([3.5, 3.4, 3.6], [1.9, 2.0, 1.8]),
        ("cutin_f1_g5", "on"): ([0.9, 0.5, 0.8], [0.7, 0.8, 0.6]),  # noisy: not significant
    })
    rows = {(r["scenario"], r["safety"]): r for r in hard.paired_min_ttc(doc)}
    assert rows[("hv_stop_v17_a8", "on")]["verdict"] == "below"
    assert rows[("hv_stop_v17_a8", "on")]["mean_diff"] == pytest.approx(-0.1033, abs=1e-3)
    assert rows[("hv_stop_v17_a8", "on")]["ci95"][1] < 0.0 and rows[("hv_stop_v17_a8", "on")]["n_pairs"] == 3
    assert rows[("hv_stop_v17_a8", "off")]["verdict"] == "equal"
    assert rows[("frame_loss_d1", "on")]["verdict"] == "above"
    assert rows[("cutin_f1_g5", "on")]["verdict"] == "above (n.s.)"
    text = "\n".join(hard.report_lines(doc))
    assert "## Min TTC: SDHL against the baseline, paired by seed" in text
    assert "SDHL's min TTC is below the baseline's in: hv_stop_v17_a8 (on, below)." in text
    doc = _ttc_doc({("frame_loss_d1", "on"): ([3.5, 3.4, 3.6], [1.9, 2.0, 1.8])})
    assert "SDHL's min TTC is below the baseline's in: no cell." in "\n".join(hard.report_lines(doc))


def _run(scenario: str, ctrl: str, safety: str, min_gap: float, jerk: float, case: str = "hard") -> dict:
    return {"case": case, "scenario": scenario, "controller": ctrl, "safety": safety, "seed": 0,
            "metrics": {"min_gap": [min_gap, 9.0], "min_ttc": [1.0, 2.0], "peak_decel": [5.0, 4.0],
                        "safety_interventions": [3, 1], "accel_range": [6.0, 5.0], "rms_jerk": [jerk, 0.5],
                        "collisions_detail": [{"rear": 2}] if min_gap < 0 else []}}


def test_comparison_lines_put_campaigns_side_by_side_and_the_cli_checks_its_arguments(tmp_path: Path) -> None:
    a = {"runs": [_run("hv_stop_v17_a8", "sdhl", "on", 2.0, 6.1), _run("hv_stop_v17_a8", "sdhl", "off", -5.0, 3.9)]}
    b = {"runs": [_run("hv_stop_v17_a8", "sdhl", "on", 4.25, 3.6), _run("hv_stop_v17_a8", "sdhl", "off", 1.0, 3.0)]}
    lines = hard.comparison_lines({"hinge": a, "cvar": b})
    assert "collided (hinge/cvar)" in lines[0] and "RMS jerk (hinge/cvar)" in lines[0]
    on = next(x for x in lines if "| on |" in x)
    assert "| 2.00 / 4.25 |" in on and "| 6.10 / 3.60 |" in on and "| 4 / 4 |" in on
    off = next(x for x in lines if "| off |" in x)
    assert "| 1 / 0 |" in off
    human = {"runs": [_run(None, "sdhl", "on", 3.0, 1.0, case="human")]}
    assert "| all | on | sdhl |" in "\n".join(hard.comparison_lines({"x": human}, "human"))
    p = tmp_path / "a.json"
    p.write_text(json.dumps(a))
    out = subprocess.run([sys.executable, "-m", "hil_sim.hard", "compare", f"hinge={p}"], capture_output=True,
                         text=True, cwd=ROOT)
    assert out.returncode == 0 and "hv_stop_v17_a8" in out.stdout
    for bad in ("nolabel", f"x={tmp_path / 'missing.json'}"):
        out = subprocess.run([sys.executable, "-m", "hil_sim.hard", "compare", bad], capture_output=True, text=True,
                             cwd=ROOT)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()[-1]) > 0
