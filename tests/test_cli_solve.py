"""`sdhl generate` / `sdhl solve` as a user runs them: JSON contract, exit codes, one-line errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from sdhl_runtime.config import SdhlConfig

from _solvers import ROOT, TEST_BUILD, ensure

STATE = {
    "follower_index": 2,
    "ego": {"v": 17.0, "a": 0.0},
    "leader": {"v": 16.0, "a": -1.0, "gap_to_ego": 33.0, "radar_gap": 15.0, "radar_range_rate": -1.0},
    "predecessor": {"v": 16.5, "a": -0.5, "gap": 14.0, "plan": [-0.5, -0.8]},
}


def sdhl(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    exe = [sys.executable, "-m", "sdhl_runtime.cli"]
    return subprocess.run([*exe, *args], input=stdin, capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.fixture(scope="module", autouse=True)
def solvers():
    ensure(SdhlConfig())
    ensure(SdhlConfig(controller="baseline"))


def test_solve_json_contract(tmp_path):
    path = tmp_path / "state.json"
    path.write_text(json.dumps(STATE))
    for controller in ("sdhl", "baseline"):
        out = sdhl("solve", "--state", str(path), "--controller", controller, "--json", "--build-dir", str(TEST_BUILD))
        assert out.returncode == 0, out.stderr
        res = json.loads(out.stdout)
        for key in ("u0", "U", "objective", "status", "solve_time_us", "x0", "params", "tree"):
            assert key in res
        assert res["status"] == "ok"
        assert len(res["U"]) == 10 and res["U"][0] == res["u0"]
        assert -5.0 <= res["u0"] <= 3.0
        assert res["x0"] == pytest.approx([2 * 15 + 4.5 - 33.0, -1.0, 1.0, -0.5, 0.0])
        p = res["params"]
        for key in ("dt", "horizon", "n_max", "tau_a", "Q", "R", "e", "M", "a_min", "a_max", "desired_gap",
                    "vehicle_length", "driver"):
            assert key in p
        assert set(p["driver"]) >= {"v0", "beta", "s_c", "alpha", "sigma0", "intervals"}
        tree = res["tree"]
        for key in ("parent", "depth", "prob", "a_leader", "a_pred", "v_leader", "radar_gap"):
            assert len(tree[key]) == res["nodes"]
        assert tree["parent"][0] == -1
        assert res["nodes"] == (50 if controller == "sdhl" else 11)


@pytest.mark.parametrize("text, field", [
    ("{not json", "malformed JSON"),
    ("[1, 2]", "state"),
    (json.dumps({**STATE, "ego": {"a": 0.0}}), "ego.v"),
    (json.dumps({k: v for k, v in STATE.items() if k != "leader"}), "leader"),
    (json.dumps({**STATE, "predecessor": {"v": 1.0, "a": 0.0}}), "predecessor.gap"),
    (json.dumps({**STATE, "ego": {"v": -3.0, "a": 0.0}}), "ego.v"),
    ('{"follower_index": 1, "ego": {"v": NaN, "a": 0}, "leader": {}}', "ego.v"),
    (json.dumps({**STATE, "leader": {**STATE["leader"], "v": "fast"}}), "leader.v"),
    (json.dumps({**STATE, "follower_index": 0}), "follower_index"),
    (json.dumps({**STATE, "predecessor": {**STATE["predecessor"], "plan": [0.0, 1e9]}}), "predecessor.plan[1]"),
    (json.dumps({**STATE, "leader": {**STATE["leader"], "radar_gap": -1}}), "leader.radar_gap"),
])
def test_bad_state_exits_2_with_one_line_naming_field(text, field):
    out = sdhl("solve", "--state", "-", "--json", "--build-dir", str(TEST_BUILD), stdin=text)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""


def test_missing_library_says_how_to_regenerate(tmp_path):
    path = tmp_path / "state.json"
    path.write_text(json.dumps(STATE))
    out = sdhl("solve", "--state", str(path), "--build-dir", str(tmp_path / "nowhere"))
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1
    assert "sdhl generate" in out.stderr and "not found" in out.stderr


def test_mismatched_library_is_refused_naming_both_hashes(tmp_path):
    path = tmp_path / "state.json"
    path.write_text(json.dumps(STATE))
    build = tmp_path / "build"
    shutil.copytree(TEST_BUILD / "sdhl_n50", build / "sdhl_n50")
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"driver": {"v0": 25.0, "beta": 1.0, "s_c": 6.0, "alpha": 2.0, "sigma0": 0.4}}))
    out = sdhl("solve", "--state", str(path), "--build-dir", str(build), "--driver-params", str(params))
    assert out.returncode == 2
    msg = out.stderr.strip()
    from sdhl_runtime.config import load_driver_params, spec_hash

    assert spec_hash(SdhlConfig()) in msg and spec_hash(load_driver_params(params)) in msg
    assert "sdhl generate" in msg and len(msg.splitlines()) == 1


def test_generate_reuses_when_spec_unchanged(tmp_path):
    out = sdhl("generate", "--nodes", "12", "--controller", "sdhl", "--out", str(tmp_path), "--json")
    assert out.returncode == 0, out.stderr
    first = json.loads(out.stdout)["solvers"][0]
    assert first["reused"] is False
    manifest = json.loads((tmp_path / "sdhl_n12" / "manifest.json").read_text())
    assert manifest["spec_hash"] == first["spec_hash"]
    assert manifest["params"]["n_max"] == 12 and "casadi_version" in manifest
    again = json.loads(sdhl("generate", "--nodes", "12", "--controller", "sdhl", "--out", str(tmp_path),
                            "--json").stdout)["solvers"][0]
    assert again["reused"] is True


def test_generate_records_driver_params_in_manifest(tmp_path):
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"driver": {"v0": 21.0, "beta": 1.5, "s_c": 5.0, "alpha": 2.5, "sigma0": 0.35}}))
    out = sdhl("generate", "--nodes", "8", "--controller", "sdhl", "--out", str(tmp_path / "b"),
               "--driver-params", str(params), "--json")
    assert out.returncode == 0, out.stderr
    manifest = json.loads((tmp_path / "b" / "sdhl_n8" / "manifest.json").read_text())
    assert manifest["params"]["driver"]["v0"] == 21.0 and manifest["params"]["driver"]["sigma0"] == 0.35


def test_bad_driver_params_exit_2(tmp_path):
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"driver": {"v0": -1.0}}))
    out = sdhl("generate", "--out", str(tmp_path), "--driver-params", str(params))
    assert out.returncode == 2 and "driver.v0" in out.stderr


def test_params_file_sets_model_branching_and_cvar_risk(tmp_path):
    """Model kind, branching and the risk term come from the params JSON; they are in the spec hash and in
    sdhl solve's params."""
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"driver": {"model": "ou_fvdm", "lam": 0.3, "tau_r": 1.2, "sigma0": 1.5,
                                             "branching": "gauss_hermite", "branches": 3, "sigma_hv": 0.3,
                                             "tau_hv": 2.0},
                                  "risk": "cvar", "cvar_alpha": 0.8}))
    state = tmp_path / "s.json"
    state.write_text(json.dumps(STATE))
    out = sdhl("solve", "--state", str(state), "--nodes", "12", "--build-dir", str(tmp_path / "b"),
               "--driver-params", str(params), "--json")
    assert out.returncode == 2 and "sdhl generate" in out.stderr  # not built yet: refused, says how
    assert sdhl("generate", "--nodes", "12", "--controller", "sdhl", "--out", str(tmp_path / "b"),
                "--driver-params", str(params)).returncode == 0
    out = sdhl("solve", "--state", str(state), "--nodes", "12", "--build-dir", str(tmp_path / "b"),
               "--driver-params", str(params), "--json")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["params"]["risk"] == "cvar" and got["params"]["cvar_alpha"] == 0.8
    assert got["params"]["driver"]["model"] == "ou_fvdm" and got["params"]["driver"]["branching"] == "gauss_hermite"
    assert got["params"]["driver"]["sigma_hv"] == 0.3 and got["params"]["driver"]["tau_hv"] == 2.0
    assert got["status"] == "ok"
    # the HV's measured acceleration is an optional input: a braking HV makes the follower brake more (the
    # leader at the model's equilibrium gap behind it, 18.4 m at 16 m/s, follower 1 at the desired gap)
    braking = tmp_path / "braking.json"
    u0 = {}
    for a_hv in (0.0, -4.0):
        braking.write_text(json.dumps({"follower_index": 1, "ego": {"v": 16.0, "a": 0.0},
                                       "leader": {"v": 16.0, "a": 0.0, "gap_to_ego": 15.0, "radar_gap": 18.4,
                                                  "radar_range_rate": 0.0, "hv_accel": a_hv}}))
        out = sdhl("solve", "--state", str(braking), "--nodes", "12", "--build-dir", str(tmp_path / "b"),
                   "--driver-params", str(params), "--json")
        assert out.returncode == 0, out.stderr
        u0[a_hv] = json.loads(out.stdout)["u0"]
    assert u0[-4.0] < u0[0.0] - 0.01
    for value in ("NaN", '"x"', "99"):
        braking.write_text(json.dumps(STATE).replace('"radar_range_rate"', f'"hv_accel": {value}, "radar_range_rate"'))
        out = sdhl("solve", "--state", str(braking), "--nodes", "12", "--build-dir", str(tmp_path / "b"),
                   "--driver-params", str(params), "--json")
        assert out.returncode == 2 and "leader.hv_accel" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.json"
    for driver, field in (({"model": "idm"}, "driver.model"), ({"sigma_hv": -0.1}, "driver.sigma_hv"),
                          ({"sigma_hv": "x"}, "driver.sigma_hv"), ({"tau_hv": -1.0}, "driver.tau_hv")):
        bad.write_text(json.dumps({"driver": driver}))
        out = sdhl("solve", "--state", str(state), "--driver-params", str(bad), "--json")
        assert out.returncode == 2 and field in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_params_file_sets_the_trees_horizon_and_size_and_the_command_line_overrides_the_size(tmp_path):
    """``"tree": {"horizon", "n_max"}`` in the params JSON: generate builds and solve plans with them (both
    controllers: the baseline's chain is the horizon's); ``--nodes`` on the command line overrides the file's
    n_max; a bad tree is a one-line exit 2."""
    state = tmp_path / "s.json"
    state.write_text(json.dumps(STATE))
    build = str(tmp_path / "b")
    for horizon, n_max in ((5, 20), (20, 40)):
        params = tmp_path / f"h{horizon}.json"
        params.write_text(json.dumps({"driver": {}, "tree": {"horizon": horizon, "n_max": n_max}}))
        assert sdhl("generate", "--out", build, "--driver-params", str(params)).returncode == 0
        for controller, nodes in (("sdhl", n_max), ("baseline", horizon + 1)):
            # (a best-first tree stops short of its budget where every child left is below the probability floor)
            out = sdhl("solve", "--state", str(state), "--controller", controller, "--build-dir", build,
                       "--driver-params", str(params), "--json")
            assert out.returncode == 0, out.stderr
            got = json.loads(out.stdout)
            assert got["status"] == "ok" and -5.0 <= got["u0"] <= 3.0
            # N inputs; a paper-branching tree may stop a level short of N (docs/calibration.md, tree depth)
            depth = max(got["tree"]["depth"])
            assert got["params"]["horizon"] == horizon and len(got["U"]) == horizon and horizon - 1 <= depth
            assert got["params"]["n_max"] == nodes and (depth == horizon or controller == "sdhl")
            assert got["nodes"] == nodes if controller == "baseline" else horizon < got["nodes"] <= nodes
    # the command line's size over the file's
    assert sdhl("generate", "--nodes", "12", "--controller", "sdhl", "--out", build,
                "--driver-params", str(params)).returncode == 0
    out = sdhl("solve", "--state", str(state), "--nodes", "12", "--build-dir", build, "--driver-params", str(params),
               "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["params"]["n_max"] == 12 and json.loads(out.stdout)["params"]["horizon"] == 20
    bad = tmp_path / "bad.json"
    for tree, field in (({"horizon": 0}, "tree.horizon"), ({"horizon": 2.5}, "tree.horizon"),
                        ({"n_max": 1}, "tree.n_max"), ({"depth": 3}, "tree.depth"), ([], "tree")):
        bad.write_text(json.dumps({"driver": {}, "tree": tree}))
        out = sdhl("solve", "--state", str(state), "--driver-params", str(bad), "--json")
        assert out.returncode == 2 and field in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_params_file_sets_cost_weights_and_refuses_unknown_ones(tmp_path):
    from sdhl_runtime.config import load_driver_params
    from sdhl_runtime.errors import ConfigError

    p = tmp_path / "w.json"
    p.write_text(json.dumps({"driver": {}, "weights": {"e": 3.0, "M": 300.0, "Q": [15, 10, 30, 10, 1]}}))
    w = load_driver_params(p).weights
    assert (w.e, w.M, w.Q[2], w.R) == (3.0, 300.0, 30, 2.0)
    p.write_text(json.dumps({"driver": {}, "weights": {"q": 1}}))
    with pytest.raises(ConfigError, match="weights.q"):
        load_driver_params(p)
    p.write_text(json.dumps({"driver": {}, "weights": {"e": float("nan")}}))
    with pytest.raises(ConfigError, match="weights.e"):
        load_driver_params(p)


def test_errors_survive_a_process_boundary():
    """An error raised in a worker (sdhl evaluate's pool) reaches the parent as itself, message and fields intact
    (before, unpickling ConfigError failed and the pool reported only that it was broken)."""
    import pickle

    import can_dbc.errors
    from sdhl_runtime.errors import ConfigError, FrameError, InternalError, SolverError

    for err in (ConfigError("initial_speed", "no equilibrium"), FrameError("bad_crc", "0x1a2"), FrameError("stale"),
                SolverError("library missing"), InternalError("gcc failed"),
                can_dbc.errors.ConfigError("max_delta", "must be in 1..127, got 0"),
                can_dbc.errors.DbcError("sdhl.dbc: LeaderState has no E2EDataID attribute")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err) and vars(back) == vars(err)


def test_the_can_layers_errors_are_the_runtimes(monkeypatch, capsys):
    """can_dbc is a leaf with its own errors: the runtime reuses its FrameError (one class, whichever module it is
    imported from) and derives its ConfigError from it; the CLI reports them as one line, exit status 2 (1 for a
    broken DBC, which is a bug)."""
    import types

    import can_dbc
    import can_dbc.errors
    import sdhl_runtime
    from sdhl_runtime import cli
    from sdhl_runtime.errors import ConfigError, FrameError

    assert FrameError is can_dbc.FrameError is can_dbc.errors.FrameError is sdhl_runtime.FrameError
    assert issubclass(ConfigError, can_dbc.errors.ConfigError) and issubclass(ConfigError, sdhl_runtime.SdhlError)
    with pytest.raises(FrameError, match="out_of_range"):
        can_dbc.encode(can_dbc.LeaderState(speed=-1.0, accel=0.0), 0)

    def fake(raised: Exception) -> types.ModuleType:
        mod = types.ModuleType("sdhl_runtime.cli._fake")

        def add_parser(sub):
            p = sub.add_parser("fake")
            p.set_defaults(func=lambda args: (_ for _ in ()).throw(raised))

        mod.add_parser = add_parser  # type: ignore[attr-defined]
        return mod

    monkeypatch.setitem(cli.SUBCOMMANDS, "fake", "_fake")
    for raised, status in ((can_dbc.errors.FrameError("bad_crc", "LeaderState"), 2),
                           (can_dbc.errors.ConfigError("max_delta", "must be in 1..127"), 2),
                           (can_dbc.errors.DbcError("sdhl.dbc: broken"), 1), (ConfigError("--x", "bad"), 2)):
        monkeypatch.setitem(sys.modules, "sdhl_runtime.cli._fake", fake(raised))
        assert cli.main(["fake"]) == status
        err = capsys.readouterr().err
        assert err == f"sdhl fake: error: {raised}\n"


def test_evaluate_names_a_workers_bad_input_in_one_line(tmp_path):
    """A driver model with no equilibrium at the grid's cruise speed: the one line names the field and the cause."""
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"driver": {"v0": 12.0}}))
    out = sdhl("evaluate", "--grid", "paper", "--seeds", "1", "--cells", "case1_a2_r2", "--driver-params", str(params),
               "--build-dir", str(tmp_path / "b"), "--out", str(tmp_path / "ev"), "--no-progress", "--no-figures")
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert "ConfigError: initial_speed" in last and "BrokenProcessPool" not in out.stderr
