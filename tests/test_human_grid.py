"""``sdhl evaluate --grid human``: the platoon leader replays a recorded human follower exactly, the recorded leader
is the background HV; a tiny grid through the CLI with the JSON contract; malformed CSVs are one-line exit-2
errors; a stop-and-go record down to standstill runs without contact; the 1 s-ahead prediction scores against an
independent computation on hand-built trees.

Tests that need the recorded pairs read them from ``../shared/data`` and skip with the reason when it is absent.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hil_sim import evaluate as ev
from hil_sim.metrics import PREDICTION_SD_FLOOR, gaussian_scores, tree_prediction
from hil_sim.replay import human_windows, load_human_windows
from sdhl_runtime.config import SdhlConfig

from _solvers import ROOT, ensure

SDHL = str(Path(sys.executable).with_name("sdhl"))
DATA = ROOT.parent / "shared" / "data"
NGSIM = DATA / "ngsim_i80_precise_pairs.csv"
ASTAZERO = DATA / "openacc_astazero_human_pairs.csv"
SETTLE = 10.0


def need(*paths: Path) -> None:
    missing = [p for p in paths if not p.exists()]
    if missing:
        pytest.skip(f"recorded pairs not available: {missing[0]} is missing (../shared/data beside the checkout)")


@pytest.fixture(scope="module")
def build_dir() -> Path:
    ensure(SdhlConfig(controller="baseline"))
    return ensure(SdhlConfig())


def settings(build_dir: Path, n_followers: int = 2, duration: float | None = None) -> ev.Settings:
    config = SdhlConfig()
    return ev.Settings(config=config, build_dir=str(build_dir.resolve()), duration=duration,
                       n_followers=n_followers, solver_digests=ev.solver_digests(config, build_dir))


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([SDHL, "evaluate", *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)


def _one_line_exit_2(proc: subprocess.CompletedProcess, *fields: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for f in fields:
        assert f in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


# -- the leader replays the record exactly ------------------------------------------------------------------------


@pytest.mark.parametrize("pair, start", [(95, 0.0), (2, 600.0)])
def test_the_leader_replays_the_recorded_follower_exactly(build_dir: Path, pair: int, start: float) -> None:
    """Speed, broadcast acceleration, radar gap and range rate of the leader equal the record sample by sample
    (AstaZero pair 2 is the one whose gap drifted negative when the leader integrated its GNSS speed), and the
    settle leads into the record without a jump (NGSIM pair 95's first frames were rejected when the HV stepped
    from the leader's speed to the front car's at the record's start)."""
    from hil_sim.world import BACKGROUND, LEADER

    need(NGSIM, ASTAZERO)
    windows = [w.truncated(40.0) for w in load_human_windows([NGSIM, ASTAZERO], [pair]) if w.start == start]
    assert len(windows) == 1
    cell = ev.human_cells(windows)[0]
    rec = ev.execute_run(ev.RunSpec(cell, "baseline", 0, detail=True), settings(build_dir))
    series = rec["series"]  # the run's own time series (4 decimals)
    v, a, gap = (np.array(series[k], dtype=float) for k in ("v", "a", "gap"))
    w = cell.human
    hold = round(SETTLE / w.dt)
    n = v.shape[0] - hold
    assert n == len(w.v_lead)
    tol = 5.1e-5  # the stored series' rounding
    np.testing.assert_allclose(v[hold:, LEADER], w.v_lead, atol=tol, rtol=0)
    np.testing.assert_allclose(a[hold:, LEADER], w.a_lead, atol=tol, rtol=0)
    np.testing.assert_allclose(gap[hold:, LEADER], w.gap, atol=tol, rtol=0)
    np.testing.assert_allclose(v[hold:, BACKGROUND], w.v_front, atol=tol, rtol=0)
    np.testing.assert_allclose(v[hold:, BACKGROUND] - v[hold:, LEADER], np.array(w.v_front) - np.array(w.v_lead),
                               atol=2 * tol, rtol=0)
    # the settle: the leader holds its first recorded speed; the HV starts there and reaches the front car's first
    # speed without a jump; the gap integrates the speed difference into the record's first gap
    np.testing.assert_allclose(v[:hold, LEADER], w.v_lead[0], atol=tol, rtol=0)
    assert v[0, BACKGROUND] == pytest.approx(w.v_lead[0], abs=tol)
    step = np.abs(np.diff(v[:hold + 1, BACKGROUND])).max()
    assert step <= 1.5 * abs(w.v_front[0] - w.v_lead[0]) * w.dt / 0.5 + 2 * tol  # a ramp of >= 0.5 s, not a step
    rate = v[:hold + 1, BACKGROUND] - v[:hold + 1, LEADER]
    np.testing.assert_allclose(np.diff(gap[:hold + 1, LEADER]), 0.5 * (rate[1:] + rate[:-1]) * w.dt, atol=3 * tol)
    # so every frame the leader sends is plausible, at the record's start too: no rejection, no step in ACC
    m = rec["metrics"]
    assert m["rejected_frames"] == {} and m["time_in_mode"]["ACC"] == [0.0, 0.0], (m["rejected_frames"],
                                                                                  m["time_in_mode"])
    # the followers start at the desired gap at the leader's initial speed
    desired = SdhlConfig().vehicle.desired_gap
    assert gap[0, 2] == pytest.approx(desired, abs=tol) and gap[0, 3] == pytest.approx(desired, abs=tol)
    assert v[0, 2] == pytest.approx(w.v_lead[0], abs=tol) and v[0, 3] == pytest.approx(w.v_lead[0], abs=tol)
    assert rec["metrics"]["collisions"] == [0, 0]


@pytest.mark.parametrize("v0, v1, g0", [(10.0, 12.0, 5.0), (10.0, 12.0, 0.6), (12.0, 9.0, 4.0), (0.0, 3.0, 2.0),
                                          (8.0, 8.0, 20.0)])
def test_the_lead_in_is_self_consistent_and_keeps_the_gap_positive(v0: float, v1: float, g0: float) -> None:
    """Over the settle the HV goes from the leader's speed to the front car's first one along a ramp; the leader's
    gap is the trapezoidal integral of the speed difference (as the world integrates the HV), ends at the
    recorded gap, and stays >= half of it when the HV pulls away (a short first gap cuts the ramp)."""
    from hil_sim.replay import LEAD_IN_S, HumanWindow

    dt = 0.1
    w = HumanWindow(pair=1, start=0.0, dt=dt, source="synthetic", v_front=(v1, v1), v_lead=(v0, v0),
                    a_lead=(0.0, 0.0), gap=(g0, g0 + (v1 - v0) * dt))
    speeds, gaps = w.lead_in(SETTLE)
    hold = round(SETTLE / dt)
    assert len(speeds) == len(gaps) == hold + 1
    assert speeds[0] == v0 and speeds[-1] == pytest.approx(v1, abs=1e-12) and gaps[-1] == g0
    assert all(min(v0, v1) - 1e-12 <= s <= max(v0, v1) + 1e-12 for s in speeds)  # monotone, no overshoot
    # independent: integrate forward from the settle's start and land on the record's first gap
    x_hv = np.concatenate(([0.0], np.cumsum(0.5 * (np.array(speeds[1:]) + np.array(speeds[:-1])) * dt)))
    x_lead = v0 * dt * np.arange(hold + 1)
    np.testing.assert_allclose(gaps[0] + x_hv - x_lead, gaps, atol=1e-9)
    assert min(gaps) >= g0 / 2 - 1e-9
    moving = [k for k in range(hold) if speeds[k + 1] != speeds[k]]
    if v1 != v0:
        ramp = (moving[-1] - moving[0] + 1) * dt
        expected = min(LEAD_IN_S, g0 / (v1 - v0)) if v1 > v0 else LEAD_IN_S
        assert ramp == pytest.approx(expected, abs=dt + 1e-9)
        assert moving[-1] == hold - 1  # the ramp ends on the record's first sample
    else:
        assert moving == [] and gaps == [g0] * (hold + 1)
    # the world's inputs: the settle then the record, one sample per step
    bg = w.background_speeds(SETTLE)
    v, a, g = w.leader_samples(SETTLE, hold + 2)
    assert bg[:hold + 1] == speeds and bg[hold + 1] == v1
    assert v == [v0] * (hold + 2) and a == [0.0] * (hold + 2) and g[:hold + 1] == gaps
    assert w.initial_gap(SETTLE) == gaps[0]
    assert w.lead_in(0.0) == ([v1], [g0]) and w.background_speeds(0.0) == [v1, v1]  # no settle: the record


def test_a_window_start_no_lead_in_can_reach_is_a_one_line_error(tmp_path: Path) -> None:
    """A front car 12 m/s faster at a 0.5 m gap: even a one-step ramp would need a negative gap before it."""
    rows = [f"7,{k / 10:.1f},{20.0 + 0.0 * k:.2f},0.0,8.00,0.0,{0.5 + 1.2 * k:.2f}" for k in range(400)]
    bad = _csv(tmp_path, rows)
    _one_line_exit_2(run_cli("--grid", "human", "--data", str(bad), "--out", str(tmp_path / "o")),
                     "pair 7", "faster at a gap of 0.5 m")


def test_windows_cut_long_records_and_join_a_short_tail() -> None:
    need(ASTAZERO)
    from hil_sim.calib_data import load_pairs

    pair = load_pairs([ASTAZERO], [2])[0]  # 1576.9 s
    ws = human_windows([pair], window=300.0)
    assert [w.start for w in ws] == [0.0, 300.0, 600.0, 900.0, 1200.0, 1500.0]
    assert ws[-1].duration == pytest.approx(pair.duration - 1500.0)
    # contiguous: each window starts on the sample the previous one ended on
    for a, b in zip(ws, ws[1:]):
        assert a.v_lead[-1] == b.v_lead[0] and a.gap[-1] == b.gap[0]
    joined = human_windows([pair], window=520.0)  # 1576.9 = 3 x 520 + 16.9: the tail joins the third window
    assert len(joined) == 3 and joined[-1].duration == pytest.approx(pair.duration - 1040.0)


# -- a tiny grid through the CLI ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny(build_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    need(NGSIM)
    out = tmp_path_factory.mktemp("human") / "out"
    proc = run_cli("--grid", "human", "--data", str(NGSIM), "--pairs", "72,95", "--duration", "25", "--out",
                   str(out), "--tree-sizes", "10,50", "--build-dir", str(build_dir), "--json", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["runs_planned"] == 4 and summary["runs_failed"] == 0
    return out


def test_tiny_human_grid_writes_the_json_contract(tiny: Path) -> None:
    doc = json.loads((tiny / "metrics.json").read_text())
    assert doc["campaign"]["grid"] == "human" and doc["campaign"]["seeds"] == 1
    runs = doc["runs"]
    assert sorted((r["pair"], r["controller"]) for r in runs) == [
        (72, "baseline"), (72, "sdhl"), (95, "baseline"), (95, "sdhl")]
    for r in runs:
        m = r["metrics"]
        assert r["case"] == "human" and r["source"] == "ngsim_i80_precise_pairs" and r["window"] == [0.0, 15.0]
        assert m["collisions"] == [0, 0]
        assert len(m["solver_failures"]) == 2 and all(isinstance(x, int) for x in m["solver_failures"])
        assert len(m["max_inverse_ttc"]) == 2 and len(m["min_ttc"]) == 2
        for ttc, inv in zip(m["min_ttc"], m["max_inverse_ttc"]):
            assert (ttc is None and inv <= 0) or ttc == pytest.approx(1.0 / inv)
        assert set(m["time_in_mode"]) >= {"SDHL", "ACC", "STOP"}
        assert sum(v[0] for v in m["time_in_mode"].values()) == pytest.approx(SETTLE + 15.0)
        p = m["prediction"]
        # every SDHL-mode step of follower 1 from the settle on whose truth 1 s later is in the run (15 s: 141);
        # the steps in ACC/STOP (here the 0.3 s after the record starts, see docs/evaluation.md) are not scored
        fallback = round((m["time_in_mode"]["ACC"][0] + m["time_in_mode"]["STOP"][0]) / 0.1)
        assert p["horizon_s"] == 1.0 and p["scored_steps"] == 141 - fallback
        assert set(p["rmse_1s"]) == {"v_leader", "radar_gap"}
        if r["controller"] == "sdhl":
            for score in ("nll_1s", "coverage50_1s", "coverage90_1s"):
                assert set(p[score]) == {"v_leader", "radar_gap"}
            for var in ("v_leader", "radar_gap"):
                assert 0.0 <= p["coverage50_1s"][var] <= p["coverage90_1s"][var] <= 1.0
                assert math.isfinite(p["nll_1s"][var])
        else:
            assert p["nll_1s"] is None and p["coverage50_1s"] is None and p["coverage90_1s"] is None
    paired = [a for a in doc["aggregate"] if a["controller"] == "sdhl-baseline"]
    assert len(paired) == 2 and "min_ttc.f1" in paired[0]["paired"]
    keys = [h["key"] for h in doc["headline"]]
    assert keys[:4] == ["min_gap.f1", "min_gap.f2", "min_ttc.f1", "min_ttc.f2"]
    h = doc["headline"][0]
    assert h["all"]["n_cells"] == 2
    assert doc["checks"]["sdhl"]["prediction"]["scored_steps"] == sum(
        r["metrics"]["prediction"]["scored_steps"] for r in runs if r["controller"] == "sdhl")
    assert doc["checks"]["sdhl"]["leader_contacts"] == 0
    for ctrl in ("sdhl", "baseline"):  # the safety layer's counts are the runs' own, summed
        own = [r["metrics"] for r in runs if r["controller"] == ctrl]
        chk = doc["checks"][ctrl]
        assert chk["safety_interventions"] == sum(sum(m["safety_interventions"]) for m in own)
        assert chk["safety_emergency_steps"] == sum(sum(m["safety_emergency_steps"]) for m in own)
        assert chk["runs_with_safety_interventions"] == sum(1 for m in own if sum(m["safety_interventions"]))
        assert chk["follower_steps"] == sum(m["steps"] * 2 for m in own) > 0
        assert chk["safety_by_source"] == {"ngsim_i80_precise_pairs": {
            "safety_interventions": chk["safety_interventions"], "follower_steps": chk["follower_steps"]}}
    report = (tiny / "report.md").read_text()
    assert "## Human grid: safety and prediction" in report and "inside central 90 %" in report
    assert "| safety-layer interventions (follower-steps, share; windows with any; below a_min) |" in report
    assert (tiny / "fig_human_paired.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_report_counts_the_safety_layer_s_interventions_per_controller() -> None:
    """The human grid's check table: changed commands, their share of follower-steps, windows with any, and those
    below a_min; a record from before the counts existed shows a dash, not a zero."""
    from hil_sim.reports.report import _human_lines

    base = {"runs": 153, "runs_with_collision": 0}
    doc = {"checks": {
        "sdhl": {**base, "safety_interventions": 20423, "follower_steps": 948600, "runs_with_safety_interventions": 6,
                 "safety_emergency_steps": 0, "safety_by_source": {
                     "astazero": {"safety_interventions": 20423, "follower_steps": 175806},
                     "ngsim": {"safety_interventions": 0, "follower_steps": 772794}}},
        "baseline": dict(base)}}
    lines = _human_lines(doc)
    row = next(line for line in lines if line.startswith("| safety-layer interventions"))
    assert row.endswith("| 20423 (2.2 %; 6 of 153; 0) | – |")
    row = next(line for line in lines if line.startswith("| their share of the follower-steps per data set"))
    assert row.endswith("| astazero 12 %; ngsim 0 % | – |")


def test_tiny_human_grid_resumes(tiny: Path, build_dir: Path) -> None:
    proc = run_cli("--grid", "human", "--data", str(NGSIM), "--pairs", "72,95", "--duration", "25", "--out",
                   str(tiny), "--tree-sizes", "10,50", "--build-dir", str(build_dir), "--json", "--no-progress",
                   "--no-figures")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["runs_reused"] == 4 and summary["runs_executed_now"] == 0


# -- malformed input ---------------------------------------------------------------------------------------------

HEADER = "pair_id,t,v_leader,a_leader,v_follower,a_follower,gap\n"


def _csv(tmp_path: Path, rows: list[str], header: str = HEADER) -> Path:
    path = tmp_path / "pairs.csv"
    path.write_text(header + "".join(r + "\n" for r in rows))
    return path


def _good_rows(n: int = 40, gap: float = 20.0) -> list[str]:
    return [f"1,{0.1 * i:.1f},10.0,0.0,10.0,0.0,{gap}" for i in range(n)]


@pytest.mark.parametrize("what, make, fields", [
    ("NaN gap", lambda rows: rows[:5] + ["1,0.5,10.0,0.0,10.0,0.0,nan"] + rows[6:], ("column gap",)),
    ("not a number", lambda rows: rows[:5] + ["1,0.5,ten,0.0,10.0,0.0,20"] + rows[6:], ("column v_leader",)),
    ("time backwards", lambda rows: rows[:5] + ["1,0.2,10.0,0.0,10.0,0.0,20"] + rows[6:], ("column t",)),
    ("zero gap", lambda rows: rows[:5] + ["1,0.5,10.0,0.0,10.0,0.0,0.0"] + rows[6:], ("column gap", "pair 1")),
])
def test_a_malformed_csv_exits_2_with_one_line(tmp_path: Path, what: str, make, fields: tuple[str, ...]) -> None:
    path = _csv(tmp_path, make(_good_rows()))
    _one_line_exit_2(run_cli("--grid", "human", "--data", str(path), "--out", str(tmp_path / "o")), *fields)


def test_missing_column_unknown_pair_and_bad_ids_exit_2(tmp_path: Path) -> None:
    bad = _csv(tmp_path, [r.rsplit(",", 1)[0] for r in _good_rows()], header=HEADER.replace(",gap", ""))
    _one_line_exit_2(run_cli("--grid", "human", "--data", str(bad), "--out", str(tmp_path / "o")), "column gap")
    good = tmp_path / "good.csv"
    good.write_text(HEADER + "".join(r + "\n" for r in _good_rows()))
    _one_line_exit_2(run_cli("--grid", "human", "--data", str(good), "--pairs", "7", "--out", str(tmp_path / "o")),
                     "--pairs")
    _one_line_exit_2(run_cli("--grid", "human", "--data", str(good), "--pairs", "x-2", "--out",
                             str(tmp_path / "o")), "--pairs")
    _one_line_exit_2(run_cli("--grid", "human", "--data", str(good), "--followers", "0", "--out",
                             str(tmp_path / "o")), "--followers")


# -- standstill and stop-and-go ----------------------------------------------------------------------------------


def test_a_stop_and_go_record_to_standstill_runs_without_contact(build_dir: Path) -> None:
    """NGSIM pair 78: both recorded cars stop (0.0 m/s) and go again; the record itself never touches, and
    neither controller's followers do; every command stays inside its bounds."""
    need(NGSIM)
    cell = ev.human_cells(load_human_windows([NGSIM], [78]))[0]
    assert min(cell.human.v_lead) == 0.0 and min(cell.human.v_front) < 0.01
    st = settings(build_dir)
    for controller in ("sdhl", "baseline"):
        rec = ev.execute_run(ev.RunSpec(cell, controller, 0), st)
        m = rec["metrics"]
        assert [c for c in m["collisions_detail"] if c["rear"] == 1] == [], "the recording itself touched"
        assert m["collisions"] == [0, 0] and m["follower_collisions_whole_run"] == 0
        assert m["commands_out_of_bounds"] == 0
        assert m["min_gap"][0] > 0.5 and m["min_gap"][1] > 0.5
        assert m["steps"] == round((SETTLE + cell.human.duration) / 0.1)
        assert m["prediction"]["scored_steps"] > 0


# -- prediction scores against an independent computation --------------------------------------------------------


def _reference_prediction(tree: dict, steps: int, dt: float, v_bg: float, a_now: float) -> tuple[float, ...]:
    """The residual-mass mixture built node by node, each shallow node moved forward by fine time stepping of
    constant acceleration with a stop at zero speed (not the closed form of the code under test)."""
    n = len(tree["parent"])
    children = {i: [j for j in range(n) if tree["parent"][j] == i] for i in range(n)}
    atoms = []
    for i in range(n):
        d = tree["depth"][i]
        if d > steps:
            continue
        w = tree["prob"][i] if d == steps else tree["prob"][i] - sum(tree["prob"][j] for j in children[i])
        if w <= 0:
            continue
        v, gap = tree["v_leader"][i], tree["radar_gap"][i]
        a = a_now if tree["parent"][i] < 0 else tree["a_leader"][i]
        sub = 20000
        h = (steps - d) * dt / sub
        for _ in range(sub):
            v_next = max(v + a * h, 0.0)
            gap += v_bg * h - 0.5 * (v + v_next) * h
            v = v_next
        atoms.append((w, v, gap))
    W = sum(w for w, _, _ in atoms)
    mv = sum(w * v for w, v, _ in atoms) / W
    mg = sum(w * g for w, _, g in atoms) / W
    sv = math.sqrt(sum(w * (v - mv) ** 2 for w, v, _ in atoms) / W)
    sg = math.sqrt(sum(w * (g - mg) ** 2 for w, _, g in atoms) / W)
    return mv, sv, mg, sg


HAND_TREE = {
    # root; three branches at depth 1 (0.2 + 0.5 + 0.3); the middle one grows to depth 3 with one child each time
    # (residual masses 0.5 - 0.4 and 0.4 - 0.4 = 0), the last one has one child at depth 2 that brakes to a stop
    "parent": [-1, 0, 0, 0, 2, 4, 3],
    "depth": [0, 1, 1, 1, 2, 3, 2],
    "prob": [1.0, 0.2, 0.5, 0.3, 0.4, 0.4, 0.1],
    "a_leader": [0.0, -2.0, 0.5, 1.5, 0.4, 0.2, -6.0],
    "v_leader": [2.0, 1.8, 2.05, 2.15, 2.09, 2.11, 1.6],
    "radar_gap": [12.0, 12.1, 12.05, 12.0, 12.1, 12.15, 12.2],
}


def test_tree_prediction_matches_an_independent_mixture() -> None:
    for steps in (3, 10):
        got = tree_prediction(HAND_TREE, steps, 0.1, v_background=2.3, a_leader_now=0.7)
        ref = _reference_prediction(HAND_TREE, steps, 0.1, 2.3, 0.7)
        np.testing.assert_allclose(got[:4], ref, rtol=0, atol=2e-5)
        assert got[4] == 3
    # the full-depth chain of the baseline is a point: no spread
    chain = {"parent": [-1, 0, 1], "depth": [0, 1, 2], "prob": [1.0, 1.0, 1.0], "a_leader": [0.3, 0.3, 0.3],
             "v_leader": [10.0, 10.03, 10.06], "radar_gap": [20.0, 20.0, 20.0]}
    mv, sv, mg, sg, _ = tree_prediction(chain, 2, 0.1, 10.0, 0.3)
    assert (mv, mg) == (10.06, 20.0) and sv == 0.0 and sg == 0.0
    # the HV's own motion widens the gap only, and adds to the tree's spread as an independent variance
    assert tree_prediction(chain, 2, 0.1, 10.0, 0.3, hv_gap_var=0.04)[:4] == (10.06, 0.0, 20.0, 0.2)
    got = tree_prediction(HAND_TREE, 10, 0.1, v_background=2.3, a_leader_now=0.7, hv_gap_var=0.09)
    ref = _reference_prediction(HAND_TREE, 10, 0.1, 2.3, 0.7)
    np.testing.assert_allclose(got[:4], (ref[0], ref[1], ref[2], math.sqrt(ref[3] ** 2 + 0.09)), rtol=0, atol=2e-5)


def test_gaussian_scores_match_scipy() -> None:
    rng = np.random.default_rng(4)
    mu = rng.normal(0, 3, 200)
    sd = rng.uniform(0.0, 2.0, 200)
    sd[:7] = 0.0  # point predictions: scored with the floor
    y = mu + rng.normal(0, 1.0, 200)
    got = gaussian_scores(mu, sd, y)
    s = np.maximum(sd, PREDICTION_SD_FLOOR)
    assert got["nll"] == pytest.approx(float(np.mean(-stats.norm.logpdf(y, mu, s))), rel=1e-12)
    lo50, hi50 = stats.norm.interval(0.5, mu, s)
    lo90, hi90 = stats.norm.interval(0.9, mu, s)
    assert got["coverage50"] == pytest.approx(float(np.mean((y >= lo50) & (y <= hi50))))
    assert got["coverage90"] == pytest.approx(float(np.mean((y >= lo90) & (y <= hi90))))
    assert got["rmse"] == pytest.approx(float(np.sqrt(np.mean((y - mu) ** 2))))
    assert got["degenerate"] == int(np.count_nonzero(sd < PREDICTION_SD_FLOOR)) >= 7
