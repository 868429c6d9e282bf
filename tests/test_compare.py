"""``sdhl compare``: several campaigns' paired results side by side, read from their metrics.json, and the
trade-off plot; bad folders are one-line exit-2 errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sdhl_runtime.config import SdhlConfig

from _solvers import ROOT, ensure

SDHL = str(Path(sys.executable).with_name("sdhl"))
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([SDHL, *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)


def one_line_exit_2(proc: subprocess.CompletedProcess, *fields: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for f in fields:
        assert f in lines[0], proc.stderr


def fake_campaign(folder: Path, grid: str, changes: dict[str, tuple[float, float, float]], cells: int,
                  collisions: int = 0) -> Path:
    """A metrics.json in the schema `sdhl evaluate` writes (headline: key, label, better, all.mean_pct/ci95_pct)."""
    folder.mkdir(parents=True)
    headline = [{"key": k, "label": k.replace(".", ", "), "better": "lower" if "jerk" in k else "higher",
                 "all": {"n_cells": cells, "mean_pct": m, "ci95_pct": [lo, hi], "sdhl_mean": 1.0,
                         "baseline_mean": 1.0}} for k, (m, lo, hi) in changes.items()]
    checks = {c: {"runs": cells, "runs_with_collision": collisions if c == "sdhl" else 0, "solver_failures": 0,
                  "runs_ot_below_1": cells - 1, "runs_with_ot": cells, "min_gap_min": 12.5 if c == "sdhl" else 14.0,
                  "runs_min_ttc_below_4s": 0} for c in ("sdhl", "baseline")}
    doc = {"campaign": {"grid": grid, "driver": "test", "cells": [{"cell": f"c{i}"} for i in range(cells)]},
           "headline": headline, "checks": checks}
    (folder / "metrics.json").write_text(json.dumps(doc))
    return folder


@pytest.fixture(scope="module")
def real(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real (tiny) paper-grid campaign, so the reader is held to what `sdhl evaluate` writes."""
    ensure(SdhlConfig(controller="baseline"))
    build = ensure(SdhlConfig())
    out = tmp_path_factory.mktemp("cmp") / "paper"
    proc = run("evaluate", "--grid", "paper", "--cells", "case2_a-6_r5", "--seeds", "2", "--duration", "14",
               "--out", str(out), "--tree-sizes", "10", "--build-dir", str(build), "--no-figures", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    return out


def test_a_real_campaign_reads_back_its_own_headline(real: Path, tmp_path: Path) -> None:
    proc = run("compare", str(real), str(real), "--labels", "A,B", "--json", "--plot", str(tmp_path / "t.png"),
               "--x", "accel_range.f1", "--y", "accel_range.f2")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    doc = json.loads((real / "metrics.json").read_text())
    assert result["grid"] == "paper" and [c["label"] for c in result["campaigns"]] == ["A", "B"]
    assert result["keys"] == [h["key"] for h in doc["headline"]]
    for h in doc["headline"]:
        for c in result["campaigns"]:
            assert c["changes"][h["key"]]["mean_pct"] == pytest.approx(h["all"]["mean_pct"])
            assert c["changes"][h["key"]]["ci95_pct"] == pytest.approx(h["all"]["ci95_pct"])
    collisions = {c: doc["checks"][c]["runs_with_collision"] for c in ("sdhl", "baseline")}
    assert result["campaigns"][0]["checks"]["collisions"] == collisions
    assert result["warnings"] == []
    assert (tmp_path / "t.png").read_bytes()[:8] == PNG_MAGIC


def test_the_table_shows_each_campaign_s_changes_and_checks(tmp_path: Path) -> None:
    a = fake_campaign(tmp_path / "g1", "human", {"rms_jerk.f1": (-8.7, -9.3, -8.3), "min_gap.f1": (-0.6, -0.7, -0.5)},
                      153)
    b = fake_campaign(tmp_path / "g0", "human", {"rms_jerk.f1": (-25.3, -27.0, -23.1), "min_gap.f1": (-13.1, -14, -12)},
                      78, collisions=2)
    out = tmp_path / "cmp.md"
    proc = run("compare", str(a), str(b), "--out", str(out), "--plot", str(tmp_path / "p.png"), "--line")
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "| rms_jerk, f1 | -8.7 % [-9.3, -8.3] | -25.3 % [-27.0, -23.1] |" in text
    assert "| collisions, runs (SDHL / baseline) | 0 / 0 | 2 / 0 |" in text
    assert "| runs with O_t < 1 (SDHL / of) | 152 / 153 | 77 / 78 |" in text
    assert "Warning: g0 has 78 cells, g1 153; 78 in common" in text  # different cell sets are said, not refused
    assert out.read_text() == text.replace(f"plot: {tmp_path / 'p.png'}\n", "")
    assert (tmp_path / "p.png").read_bytes()[:8] == PNG_MAGIC


def test_bad_folders_and_options_are_one_line_errors(tmp_path: Path) -> None:
    good = fake_campaign(tmp_path / "good", "human", {"rms_jerk.f1": (-8.7, -9.3, -8.3)}, 10)
    paper = fake_campaign(tmp_path / "paper", "paper", {"rms_jerk.f1": (-70.0, -72.0, -68.0)}, 18)
    one_line_exit_2(run("compare", str(tmp_path / "nowhere")), "nowhere", "no metrics.json")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metrics.json").write_text("{not json")
    one_line_exit_2(run("compare", str(broken)), "broken", "not valid JSON")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "metrics.json").write_text(json.dumps({"headline": []}))
    one_line_exit_2(run("compare", str(empty)), "empty", "no headline")
    one_line_exit_2(run("compare", str(good), str(paper)), "different grids")
    one_line_exit_2(run("compare", str(good), "--labels", "a,b"), "--labels")
    one_line_exit_2(run("compare", str(good), "--plot", str(tmp_path / "p.png"), "--x", "nope"), "--x", "nope")
    one_line_exit_2(run("compare", str(good), "--plot", str(tmp_path / "p.txt")), "--plot")
