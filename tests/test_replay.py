"""`sdhl sil --replay PAIR_ID --data CSV`: the background HV drives a real leader's recorded speed."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest

from hil_sim.calib_data import load_pairs
from hil_sim.replay import replay_profile
from sdhl_runtime.config import SdhlConfig

from _solvers import ROOT, ensure

NGSIM = ROOT.parent / "shared" / "data" / "ngsim_i80_precise_pairs.csv"
pytestmark = pytest.mark.skipif(not NGSIM.exists(), reason="shared data not present")


def test_replay_profile_is_the_recorded_leader_speed():
    pair = load_pairs([NGSIM], [71])[0]
    prof = replay_profile([NGSIM], 71, duration=30.0)
    t = np.arange(0, 301) * 0.1
    np.testing.assert_allclose(prof.speed(t), pair.v_leader[:301], atol=1e-9)
    assert prof.leader_gap == pytest.approx(pair.gap[0])


def test_sil_replay_runs_closed_loop_and_background_matches_record(tmp_path):
    build = ensure(SdhlConfig())
    out = subprocess.run([sys.executable, "-m", "sdhl_runtime.cli", "sil", "--replay", "71", "--data", str(NGSIM),
                          "--duration", "20", "--out", str(tmp_path), "--build-dir", str(build), "--json"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    pair = load_pairs([NGSIM], [71])[0]
    with (tmp_path / "trajectories.csv").open() as fh:
        bg = [float(r["v"]) for r in csv.DictReader(fh) if r["vehicle"] == "0"]
    np.testing.assert_allclose(bg, pair.v_leader[:len(bg)], atol=1e-3)


def test_sil_replay_unknown_pair_exits_2(tmp_path):
    """An unknown pair is bad input: one line, exit 2, before any solver is built (an empty build folder stays
    empty; building first printed a second line whenever the solver was stale)."""
    empty = tmp_path / "solvers"
    out = subprocess.run([sys.executable, "-m", "sdhl_runtime.cli", "sil", "--replay", "99999", "--data", str(NGSIM),
                          "--out", str(tmp_path / "out"), "--build-dir", str(empty)],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "unknown pair id 99999" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not empty.exists() or not any(empty.iterdir())
