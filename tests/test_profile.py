"""``sdhl profile`` end to end on a tiny configuration, the peers' agreement, and its argument errors.

Benchmarks, not timed tests: nothing here asserts on a duration, only on the schema, agreement and invariants.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from codegen.peers import PEERS, run_peer, slack_form
from codegen.reference import node_qp, solve_reference
from hil_sim.state_stream import default_scenarios, record_stream
from sdhl_runtime.cli import main
from sdhl_runtime.config import SdhlConfig

from _solvers import ROOT, TEST_BUILD, controller

SIZES = (8, 12)
BREAKDOWN = {"tree", "condense", "solve", "call"}
TINY = ["--nodes", "8,12", "--repeat", "2", "--duration", "6", "--stream-nodes", "8",
        "--build-dir", str(TEST_BUILD)]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sdhl_runtime.cli", "profile", *args], capture_output=True,
                          text=True, cwd=ROOT)


@pytest.fixture(scope="module")
def profile_run(tmp_path_factory):
    for n in SIZES:  # build (or reuse) outside the timed run
        controller(SdhlConfig().with_nodes(n))
    png = tmp_path_factory.mktemp("profile") / "fig14.png"
    proc = _cli(*TINY, "--peers", "all", "--peer-nodes", "8", "--peer-states", "3", "--peer-repeat", "1",
                "--compiled-states", "40", "--json", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), png


def test_json_has_the_documented_schema(profile_run):
    report, _ = profile_run
    assert set(report) >= {"results", "peers"}
    assert [r["nodes"] for r in report["results"]] == list(SIZES)
    for r in report["results"]:
        for key in ("median_us", "p90_us", "p99_us", "max_us", "qp_iterations_median"):
            assert isinstance(r[key], float) and r[key] > 0, key
        assert r["median_us"] <= r["p90_us"] <= r["p99_us"] <= r["max_us"]
        assert set(r["breakdown_us"]) == BREAKDOWN
        assert all(v >= 0 for k, v in r["breakdown_us"].items() if k != "call")
        assert r["failed_steps"] == 0
        assert 1 <= r["depth_min"] <= r["depth_max"] <= SdhlConfig().tree.horizon
        assert r["tree_nodes_median"] <= r["nodes"]
        assert r["samples"] == 2 * report["stream"]["states"]
        assert r["workspace_bytes"] > 0
    assert report["stream"]["states"] == 2 * 2 * 60  # two scenarios x two followers x 6 s / 0.1 s
    assert report["slope"]["paper_us_per_10_nodes"] == 790.0


def test_step_allocates_nothing_after_warm_up(profile_run):
    report, _ = profile_run
    for r in report["results"]:
        assert r["c_allocations"]["none"], r["c_allocations"]
        assert r["c_allocations"]["calls"] == []
        assert any(name.endswith("_step.c") for name in r["c_allocations"]["sources"])
        # a leak holds at least one object (>= 16 B) per step; below 1 B per step is a stray allocation of the
        # interpreter during the 200-step window, not the step's
        assert r["python_allocations"]["retained_bytes_per_step"] < 1.0, r["python_allocations"]
    assert report["memory"]["c_allocations_none"]


def test_every_peer_agrees_with_our_u0(profile_run):
    report, _ = profile_run
    peers = report["peers"]
    assert peers["names"] == list(PEERS)
    assert [e["nodes"] for e in peers["results"]] == [8] and peers["states"] == 3
    for name in PEERS:
        p = peers["results"][0][name]
        assert p["max_u0_error"] <= 1e-5, (name, p)
        assert p["agree"] and p["failures"] == [], (name, p)
        assert p["median_us"] > 0 and p["ratio"] > 0
        assert p["timed"] and p["solver"]


def test_compiled_peers_solve_our_qp_and_agree(profile_run):
    """DAQP (C, the backup), PIQP and ProxSuite on the QP our IPM solves: timed by their own clocks, with
    iterations, failures and agreement per size."""
    report, _ = profile_run
    compiled = report["compiled_peers"]
    assert compiled["names"] == ["daqp", "piqp", "proxsuite"] and compiled["states"] == 40
    assert [e["nodes"] for e in compiled["results"]] == [8]  # the --peer-nodes sizes
    for e in compiled["results"]:
        assert e["ours"]["failures"] == 0 and e["ours"]["ratio_to_ours"] == 1.0
        for name in ("ours", *compiled["names"]):
            p = e[name]
            assert "unavailable" not in p, p
            assert p["qp_median_us"] > 0 and p["qp_p99_us"] >= p["qp_median_us"] and p["iterations_median"] >= 1
        # DAQP and PIQP solve every QP; ProxSuite's failures are counted, not hidden
        for name in ("daqp", "piqp"):
            assert e[name]["failures"] == 0
            assert e[name]["max_u0_difference"] <= 1e-5 and abs(e[name]["max_objective_gap"]) <= 1e-7


def test_compiled_qp_export_is_the_qp_the_step_solved():
    """The exported condensed QP with the merged hinge rows: our U is its minimiser (no feasible descent found by
    Clarabel on the same data), and its objective plus the constants is the step's eq. 16 objective."""
    from codegen.compiled_peers import condensed_qp

    config = SdhlConfig()
    ctrl = controller(config)
    stream = record_stream(lambda: controller(config), default_scenarios(duration=8.0), config=config)
    for s in stream.subset(25):
        r = ctrl.step(s)
        qp = condensed_qp(ctrl, r.depth)
        _, _, c_quad, c_hinge = ctrl.condensed()
        U = np.array(r.U[:r.depth])
        assert qp.objective(U) + c_quad + c_hinge == pytest.approx(r.objective, rel=1e-9)
        ref = solve_reference(node_qp(config, s))
        assert qp.objective(np.array(ref.U[:r.depth])) + c_quad + c_hinge >= r.objective - 1e-7 * abs(r.objective)


def test_plot_writes_a_png(profile_run):
    _, png = profile_run
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_peers_match_the_reference_on_replayed_states():
    """In process, on closed-loop states of a 12-node tree: each peer, ours and Clarabel's reference agree."""
    config = SdhlConfig().with_nodes(12)
    ctrl = controller(config)
    stream = record_stream(lambda: controller(config), default_scenarios(duration=6.0), config=config)
    states = stream.subset(4)
    ours = [ctrl.step(s).u0 for s in states]
    ref = [solve_reference(node_qp(config, s)).U[0] for s in states]
    np.testing.assert_allclose(ours, ref, atol=1e-5, rtol=0)
    qps = [slack_form(config, s) for s in states]
    for name in PEERS:
        run = run_peer(name, config, states, ours, repeat=1, qps=qps)
        assert run.failures == [], (name, run.failures)
        assert max(run.u0_errors) <= 1e-5, (name, run.u0_errors)


def test_stream_gives_follower_two_the_predecessor_plan():
    config = SdhlConfig().with_nodes(8)
    stream = record_stream(lambda: controller(config), default_scenarios(duration=6.0), config=config)
    f1 = [s for s in stream.states if s.follower_index == 1]
    f2 = [s for s in stream.states if s.follower_index == 2]
    assert len(f1) == len(f2) == 2 * 60
    assert all(s.pred_plan == () for s in f1)
    assert f2[0].pred_plan == ()  # no plan before the predecessor's first step
    assert all(len(s.pred_plan) == 4 for s in f2[1:60])
    # the stream is not one state repeated: the braking scenario moves the leader
    assert len({round(s.a_leader, 6) for s in stream.states}) > 20


def test_human_table_without_peers():
    proc = _cli(*TINY, "--peers", "none")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[1].split()[:5] == ["nodes", "median", "p90", "p99", "max"]
    assert [ln.split()[0] for ln in lines[2:4]] == ["8", "12"]
    assert any(ln.startswith("slope") for ln in lines)


@pytest.mark.parametrize("bad", ["0", "abc", "6000", "10,,20"])
def test_bad_nodes_exit_2_with_one_line(bad, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["profile", "--nodes", bad, "--build-dir", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--nodes" in err, err


def test_peer_nodes_outside_the_profiled_sizes_exit_2(capsys, tmp_path):
    assert main(["profile", "--nodes", "8", "--peer-nodes", "12", "--build-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--peer-nodes" in err, err


def test_unknown_peer_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["profile", "--peers", "casadi,quadprog"])
    assert exc.value.code == 2
    assert "quadprog" in capsys.readouterr().err
