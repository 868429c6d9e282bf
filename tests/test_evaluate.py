"""``sdhl evaluate``: statistics with known answers, deterministic runs, a small grid end to end (files and
schema), resume after an interruption, a real Dask LocalCluster against the local pool, and the one-line errors."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil_sim import evaluate as ev
from hil_sim.eval_stats import mean_ci, paired_difference, pooled_relative_change
from sdhl_runtime.cli import main
from sdhl_runtime.config import SdhlConfig

from _solvers import ROOT, ensure

SDHL = str(Path(sys.executable).with_name("sdhl"))
CELLS = "case1_a2_r2,case2_a-6_r5"
DURATION = 14.0  # 10 s settle + 4 s of manoeuvre: short, but every MOE is defined
# fields that depend on the machine's timing, not on the seed
TIMING_FIELDS = {"compute_time_us", "compute_histogram", "wall_time_s", "realtime_factor", "deadline_misses"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def build_dir() -> Path:
    ensure(SdhlConfig(controller="baseline"))
    return ensure(SdhlConfig())


def deterministic(record: dict) -> dict:
    out = {k: v for k, v in record.items() if k != "host"}
    out["metrics"] = {k: v for k, v in record["metrics"].items() if k not in TIMING_FIELDS}
    return out


# -- statistics with known answers ----------------------------------------------------------------------------


def test_mean_ci_is_the_student_t_interval() -> None:
    got = mean_ci([1.0, 2.0, 3.0])
    half = 4.302652729911275 * 1.0 / math.sqrt(3)  # t_{0.975, 2} * s / sqrt(n), s = 1
    assert got["mean"] == pytest.approx(2.0) and got["std"] == pytest.approx(1.0)
    assert got["ci95"] == pytest.approx([2.0 - half, 2.0 + half])
    one = mean_ci([5.0, None, math.inf])
    assert one == {"n": 1, "n_nonfinite": 2, "mean": 5.0, "std": None, "ci95": None}
    assert mean_ci([])["mean"] is None


def test_paired_difference_of_a_constant_shift_has_no_spread() -> None:
    base = [10.0, 12.0, 8.0, 11.0]
    sdhl = [b - 2.0 for b in base]  # SDHL 2 lower on every seed
    got = paired_difference(sdhl, base)
    assert got["n_pairs"] == 4 and got["mean_diff"] == pytest.approx(-2.0)
    assert got["ci95"] == pytest.approx([-2.0, -2.0])
    assert got["rel_change_pct"] == pytest.approx(-2.0 / 10.25 * 100)
    lo, hi = got["rel_ci95_pct"]
    assert lo <= got["rel_change_pct"] <= hi < 0
    # a pair with a missing value is dropped as a pair
    assert paired_difference([1.0, None, 3.0], [2.0, 2.0, None])["n_pairs"] == 1


def test_pooled_relative_change_is_the_mean_over_cells() -> None:
    cells = [([5.0, 5.0, 5.0], [10.0, 10.0, 10.0]), ([9.0, 9.0, 9.0], [10.0, 10.0, 10.0])]  # -50 %, -10 %
    got = pooled_relative_change(cells)
    assert got["n_cells"] == 2 and got["mean_pct"] == pytest.approx(-30.0)
    assert got["ci95_pct"] == pytest.approx([-30.0, -30.0])
    assert pooled_relative_change([([1.0], [0.0])])["n_cells"] == 0


def test_scalars_name_followers_and_combine_them() -> None:
    m = {"accel_range": [2.0, 1.0], "min_ps": [0.9, 0.8], "min_gap": [10.0, 12.0], "mean_ps": [1.0, 0.5],
         "max_inverse_ttc": [0.1, None], "oscillation_transfer": [0.5], "string_stability": {"peak_gain": 1.2},
         "compute_time_us": {"median": 40.0}, "follower_collisions_whole_run": 0}
    s = ev.scalars(m)
    assert s["accel_range.f1"] == 2.0 and s["accel_range.f2"] == 1.0
    assert s["min_ps.min"] == 0.8 and s["min_gap.min"] == 10.0 and s["mean_ps.mean"] == 0.75
    assert s["max_inverse_ttc.max"] is None  # an unknown follower value may be the maximum
    assert s["oscillation_transfer"] == 0.5 and s["string_stability_gain"] == 1.2
    assert s["compute_time_us.median"] == 40.0 and s["collisions.total"] == 0.0
    assert s["rms_jerk.f1"] is None


# -- plan and runs ------------------------------------------------------------------------------------------------


def test_plan_is_paired_and_keeps_series_of_the_first_seed() -> None:
    cells = ev.paper_cells()
    assert len(cells) == 18 and len({c.id for c in cells}) == 18
    specs = ev.plan(cells, [3, 4, 5])
    assert len(specs) == 18 * 3 * 2 and len({s.id for s in specs}) == len(specs)
    for cell in cells:
        for ctrl in ev.CONTROLLERS:
            assert sorted(s.seed for s in specs if s.cell == cell and s.controller == ctrl) == [3, 4, 5]
    assert {(s.seed, s.detail) for s in specs} == {(3, True), (4, False), (5, False)}
    with pytest.raises(ev.ConfigError, match="--cells"):
        ev.select_cells(cells, ["case3_a1_r1"], "paper")


def test_a_run_is_deterministic_given_its_seed(build_dir: Path) -> None:
    settings = ev.Settings(config=SdhlConfig(), build_dir=str(build_dir), duration=DURATION,
                           tree_cell="case2_a-6_r5")
    spec = ev.RunSpec(ev.Cell(2, -6.0, 5.0), "sdhl", 7, detail=True)
    a, b = ev.execute_run(spec, settings), ev.execute_run(spec, settings)
    assert deterministic(a) == deterministic(b)
    assert a["tree"]["t"] == pytest.approx(settings.tree_time) and len(a["tree"]["parent"]) == 50
    assert a["tree"]["parent"][0] == -1 and a["tree"]["status"] == "ok"
    other = ev.execute_run(ev.RunSpec(spec.cell, "sdhl", 8), settings)
    assert other["metrics"]["accel_range"] != a["metrics"]["accel_range"]  # the seed matters
    assert len(a["series"]["v"]) == round(DURATION / 0.1) + 1


# -- a small grid end to end --------------------------------------------------------------------------------------


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([SDHL, "evaluate", *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)


@pytest.fixture(scope="module")
def campaign(build_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "out"
    proc = run_cli("--grid", "paper", "--cells", CELLS, "--seeds", "2", "--duration", str(DURATION), "--out",
                   str(out), "--workers", "2", "--tree-sizes", "10,50", "--build-dir", str(build_dir), "--json",
                   "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["runs_planned"] == 8 and summary["runs_executed_now"] == 8 and summary["runs_failed"] == 0
    return out


def test_small_grid_writes_every_file_with_the_contract_schema(campaign: Path) -> None:
    doc = json.loads((campaign / "metrics.json").read_text())
    assert {"runs", "aggregate", "headline", "checks", "campaign", "compute_time"} <= set(doc)
    assert len(doc["runs"]) == 8
    for run in doc["runs"]:
        assert {"case", "accel", "range", "controller", "seed", "metrics"} <= set(run)
        m = run["metrics"]
        for key in ("collisions", "min_gap", "accel_range", "min_ps", "fft_mean_magnitude", "fft_mean_frequency"):
            assert len(m[key]) == 2, key  # one entry per follower, as for `sdhl sil`
        assert len(m["oscillation_transfer"]) == 1
        assert {"median", "p99", "max"} <= set(m["compute_time_us"])
        assert {"deadline_misses", "rejected_frames", "mode_changes", "string_stability", "mean_ps",
                "max_inverse_ttc", "tree_depth"} <= set(m)
        assert m["t_start"] == pytest.approx(10.0) and m["partial"] is False
    assert {(r["case"], r["accel"], r["range"]) for r in doc["runs"]} == {(1, 2.0, 2.0), (2, -6.0, 5.0)}
    per_ctrl = [a for a in doc["aggregate"] if a["controller"] in ("sdhl", "baseline")]
    paired = [a for a in doc["aggregate"] if a["controller"] == "sdhl-baseline"]
    assert len(per_ctrl) == 4 and len(paired) == 2
    for a in per_ctrl:
        assert a["n"] == 2
        stat = a["metrics"]["accel_range.f1"]
        assert stat["ci95"][0] <= stat["mean"] <= stat["ci95"][1]
    for a in paired:
        p = a["paired"]["accel_range.f1"]
        assert p["n_pairs"] == 2 and {"mean_diff", "ci95", "rel_change_pct", "rel_ci95_pct"} <= set(p)
    keys = {h["key"] for h in doc["headline"]}
    assert {"accel_range.f1", "accel_range.f2", "fft_mean_magnitude.mean", "fft_mean_frequency.mean", "min_ps.min",
            "min_gap.min", "oscillation_transfer"} <= keys
    assert all({"all", "case1", "case2", "verdict", "paper"} <= set(h) for h in doc["headline"])
    assert doc["checks"]["sdhl"]["runs_with_collision"] == 0
    assert [r["nodes"] for r in doc["compute_time"]["results"]] == [10, 50]
    runs = sorted(p.name for p in (campaign / "runs").iterdir())
    assert len(runs) == 8 and all(n.endswith(".json") for n in runs)
    report = (campaign / "report.md").read_text()
    for text in ("## Headline", "−58.82 %", "## Computation time", "## Where we agree", "case2_a-6_r5",
                 "fig_tree.png"):
        assert text in report
    figures = {p.name for p in campaign.glob("fig_*.png")}
    assert {"fig_trajectories_case1_a2_r2.png", "fig_trajectories_case2_a-6_r5.png", "fig_tree.png",
            "fig_accel_range.png", "fig_spectra_case1.png", "fig_spectra_case2.png", "fig_min_ps.png",
            "fig_min_gap.png", "fig_ot.png", "fig_compute_time.png", "fig_fft_magnitude.png",
            "fig_fft_frequency.png"} <= figures
    for name in figures:
        data = (campaign / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name


def test_rerun_resumes_and_redoes_only_missing_runs(campaign: Path, build_dir: Path) -> None:
    runs = sorted((campaign / "runs").glob("*.json"))
    before = {p.name: p.read_text() for p in runs}
    runs[0].unlink()
    runs[1].write_text(runs[1].read_text()[:100])  # a torn file is not a finished run
    (campaign / "runs" / ".stale.123.tmp").write_text("{")
    proc = run_cli("--grid", "paper", "--cells", CELLS, "--seeds", "2", "--duration", str(DURATION), "--out",
                   str(campaign), "--tree-sizes", "10,50", "--build-dir", str(build_dir), "--json", "--no-progress",
                   "--no-figures")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert (summary["runs_executed_now"], summary["runs_reused"]) == (2, 6)
    assert not list((campaign / "runs").glob(".*.tmp"))
    log = [json.loads(line) for line in (campaign / "invocations.jsonl").read_text().splitlines()]
    assert [entry["executed"] for entry in log[-2:]] == [8, 2]  # the timing of earlier invocations is kept
    after = {p.name: json.loads(p.read_text()) for p in (campaign / "runs").glob("*.json")}
    assert set(after) == set(before)
    for name in (runs[0].name, runs[1].name):
        assert deterministic(after[name]) == deterministic(json.loads(before[name]))


def test_interrupted_campaign_keeps_finished_runs_and_resumes(build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = ["--grid", "paper", "--cells", "case1_a1_r1", "--seeds", "3", "--duration", "30", "--out", str(out),
            "--workers", "1", "--tree-sizes", "50", "--build-dir", str(build_dir), "--no-progress", "--no-figures"]
    # Ctrl-C's default action in the child, whatever this process inherited: a shell without job control starts
    # background commands with SIGINT ignored, and an ignored SIGINT survives exec (Python then never raises
    # KeyboardInterrupt)
    proc = subprocess.Popen([SDHL, "evaluate", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not list((out / "runs").glob("*.json")) and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "rerun the same command to resume" in err
    saved = {p.name for p in (out / "runs").glob("*.json")}
    assert 1 <= len(saved) < 6
    for p in (out / "runs").glob("*.json"):
        assert json.loads(p.read_text())["metrics"]["partial"] is False
    again = run_cli(*args, "--json")
    assert again.returncode == 0, again.stderr
    summary = json.loads(again.stdout)
    assert summary["runs_reused"] == len(saved) and summary["runs_executed_now"] == 6 - len(saved)


@pytest.mark.filterwarnings("ignore::ResourceWarning", "ignore::UserWarning")
def test_dask_local_cluster_gives_the_local_pool_results(campaign: Path, build_dir: Path, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    cells = ev.select_cells(ev.paper_cells(), CELLS.split(","), "paper")
    settings = ev.Settings(config=SdhlConfig(), build_dir=str(build_dir.resolve()), duration=DURATION,
                           tree_cell=ev.tree_cell_id(cells), solver_digests=ev.solver_digests(SdhlConfig(), build_dir))
    specs = ev.plan(cells, [0, 1])
    # threads in this process (so two runs share one process: their virtual CAN channels must not cross-talk),
    # but a real TCP scheduler on loopback, reached by address as an external cluster would be
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", scheduler_port=0, dashboard_address=":0") as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        pool = ev.DaskPool(cluster.scheduler_address, connect_timeout=10)
        try:
            outcome = ev.run_campaign(specs, settings, ev.RunStore(tmp_path), pool, progress=False)
        finally:
            pool.close()
    assert outcome.failed == [] and outcome.executed == len(specs) and "Dask" in outcome.executor
    for spec in specs:
        local = json.loads((campaign / "runs" / f"{spec.id}.json").read_text())
        assert deterministic(outcome.records[spec.id]) == deterministic(local), spec.id


def test_compute_time_measurement_through_the_public_controller_api(build_dir: Path) -> None:
    settings = ev.Settings(config=SdhlConfig(), build_dir=str(build_dir), duration=12.0)
    rec = ev.execute_run(ev.RunSpec(ev.Cell(1, 1.0, 1.0), "sdhl", 0, detail=True), settings)
    states = ev.inputs_from_series(rec["series"], 2, SdhlConfig().vehicle.vehicle_length)
    assert len(states) == 121 and states[0].follower_index == 2
    res = ev.measure_compute_time(SdhlConfig(), build_dir, [50], states[:30], repeat=1, allow_generate=False)
    (r,) = res["results"]
    assert r["nodes"] == 50 and r["samples"] == 30 and 0 < r["median_us"] <= r["p99_us"] <= r["max_us"]
    assert 1 <= r["depth_min"] <= r["depth_median"] <= 10


def test_replay_traces_hold_the_first_speed_over_the_settle(tmp_path: Path) -> None:
    from hil_sim.eval_replay import REPLAY_WINDOWS, default_data_dir, load_traces

    if not default_data_dir().is_dir():
        pytest.skip("no shared data beside the checkout")
    traces = load_traces(None, [w for w in REPLAY_WINDOWS if w.pair in (54, 167)])
    cells = ev.replay_cells(traces)
    assert [c.id for c in cells] == ["replay_p54_t0", "replay_p167_t300"]
    cell = cells[1]
    assert len(cell.speeds) == 600  # 300 s .. 360 s at 10 Hz
    settings = ev.Settings(config=SdhlConfig(), build_dir="unused")
    assert settings.run_duration(cell) == pytest.approx(10.0 + 59.9)
    profile = cell.profile(settings.run_duration(cell), 10.0)
    t = np.arange(0, 100) * 0.1
    assert np.allclose(profile.speed(t), cell.speeds[0])
    assert profile.speed(10.0 + 22.0) == pytest.approx(cell.speeds[220])
    assert ev.Settings(config=SdhlConfig(), build_dir="unused", duration=30.0).run_duration(cell) == 30.0


# -- errors: exit 2 with one line --------------------------------------------------------------------------------


def _one_line_exit_2(proc: subprocess.CompletedProcess, field: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], proc.stderr
    assert proc.stdout == ""


def test_bad_grid_unreachable_scheduler_and_unwritable_out_exit_2(tmp_path: Path, build_dir: Path) -> None:
    _one_line_exit_2(run_cli("--grid", "nope", "--out", str(tmp_path / "a")), "--grid")
    t0 = time.monotonic()
    proc = run_cli("--scheduler", "tcp://127.0.0.1:1", "--connect-timeout", "1", "--out", str(tmp_path / "b"),
                   "--build-dir", str(build_dir), "--no-progress")
    _one_line_exit_2(proc, "--scheduler")
    assert time.monotonic() - t0 < 30
    _one_line_exit_2(run_cli("--scheduler", "127.0.0.1:8786", "--out", str(tmp_path / "c")), "--scheduler")
    blocker = tmp_path / "file"
    blocker.write_text("")
    _one_line_exit_2(run_cli("--out", str(blocker / "sub")), "--out")
    _one_line_exit_2(run_cli("--cells", "case9_a1_r1", "--out", str(tmp_path / "d"), "--build-dir", str(build_dir)),
                     "--cells")
    _one_line_exit_2(run_cli("--seeds", "0", "--out", str(tmp_path / "e")), "--seeds")
    bad = tmp_path / "profile.json"
    bad.write_text('{"results": []}')
    assert main(["evaluate", "--profile", str(bad), "--out", str(tmp_path / "f"), "--cells", "case1_a1_r1",
                 "--seeds", "1", "--duration", "11.5", "--build-dir", str(build_dir), "--workers", "1",
                 "--no-progress"]) == 2
    assert not (tmp_path / "f" / "runs").exists()  # refused before any run


def test_nodes_sets_the_tree_size_of_every_sdhl_run(tmp_path: Path, build_dir: Path) -> None:
    """--nodes 20: the SDHL runs use (and build) the 20-node solver, recorded in the records and the campaign;
    the baseline's one-branch tree is the same; a size out of range is a one-line error."""
    out = tmp_path / "n20"
    proc = run_cli("--cells", "case2_a-6_r5", "--seeds", "1", "--duration", "12", "--nodes", "20", "--out", str(out),
                   "--build-dir", str(build_dir), "--tree-sizes", "10", "--no-figures", "--no-progress", "--json")
    assert proc.returncode == 0, proc.stderr
    sdhl = json.loads((out / "runs" / "case2_a-6_r5__sdhl__s0000.json").read_text())
    base = json.loads((out / "runs" / "case2_a-6_r5__baseline__s0000.json").read_text())
    from sdhl_runtime.config import spec_hash

    variant = build_dir / "variants" / spec_hash(SdhlConfig().with_nodes(20))  # not the default: its own folder
    assert sdhl["solver_sha256"] == ev.file_digest(variant / "sdhl_n20" / "libsdhl_n20.so")
    assert base["solver_sha256"] == ev.file_digest(variant / "baseline_n11" / "libbaseline_n11.so")
    assert "sdhl_n20" in json.loads((out / "metrics.json").read_text())["campaign"]["solvers"]
    _one_line_exit_2(run_cli("--nodes", "1", "--out", str(tmp_path / "bad"), "--build-dir", str(build_dir)), "n_max")


def test_scheduler_without_distributed_installed_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(ev.ConfigError, match=r"--scheduler: needs the 'distributed' package"):
        ev.DaskPool("tcp://127.0.0.1:8786", connect_timeout=1)


def test_a_solver_rebuilt_during_the_campaign_fails_the_run_instead_of_mixing(build_dir: Path) -> None:
    digests = dict(ev.solver_digests(SdhlConfig(), build_dir))
    assert ev.check_solver(SdhlConfig(), build_dir, digests["sdhl"]) == digests["sdhl"]
    settings = ev.Settings(config=SdhlConfig(), build_dir=str(build_dir), duration=11.5,
                           solver_digests=(("sdhl", "0" * 64), ("baseline", digests["baseline"])))
    with pytest.raises(ev.SdhlError, match="rebuilt after the campaign started"):
        ev.execute_run(ev.RunSpec(ev.Cell(1, 1.0, 1.0), "sdhl", 0), settings)
    spec = ev.RunSpec(ev.Cell(1, 1.0, 1.0), "baseline", 0)
    assert settings.fingerprint(spec) != ev.Settings(config=SdhlConfig(), build_dir=str(build_dir),
                                                     duration=11.5).fingerprint(spec)
