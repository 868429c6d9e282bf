"""Driver-model calibration (issue 6): synthetic recovery, the batched replay, the CSV boundary, the CLI.

Synthetic pairs are generated from known parameters with the model's own noise, behind leaders whose speed
oscillates (two sines, different means per pair so that the gaps span the optimal-velocity curve).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from hil_sim.calib_data import Pair, load_pairs, one_step_samples, parse_pair_ids
from hil_sim.calib_sim import TrajectoryBatch
from hil_sim.calib_data import OneStepSamples
from hil_sim.calibration import (Z90, CalibrationSettings, Objective, OneStepTerms, ParamSpace, TrajectoryTerms,
                                 _pool, assign_folds, batched_newton, calibrate, crossfit_sigma0, estimate_sigma0,
                                 evaluate_model, residuals, split_pairs)
from sdhl_runtime.cli import main
from sdhl_runtime.config import DriverModel, load_driver_params
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.driver_model import mean_acceleration, one_step_loglik, optimal_velocity

DT = 0.1
TRUE = DriverModel(v0=20.0, beta=1.0, s_c=6.0, alpha=2.0, sigma0=0.25)
COLUMNS = ["pair_id", "t", "v_leader", "a_leader", "v_follower", "a_follower", "gap"]


def _equilibrium_gap(model: DriverModel, v: float) -> float:
    """Gap at which v_op(gap) = v (bisection; v below the curve's supremum)."""
    lo, hi = 0.0, 500.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if optimal_velocity(model, mid) < v else (lo, mid)
    return 0.5 * (lo + hi)


def synthetic_pair(pair_id: int, model: DriverModel, rng: np.random.Generator, seconds: float = 150.0,
                   v_mean: float = 10.0) -> dict[str, np.ndarray]:
    n = int(round(seconds / DT)) + 1
    t = np.arange(n) * DT
    ph = rng.uniform(0, 2 * np.pi, 2)
    v_l = np.maximum(v_mean + 4.0 * np.sin(2 * np.pi * t / 45.0 + ph[0]) + 1.5 * np.sin(2 * np.pi * t / 11.0 + ph[1]),
                     0.0)
    x_l = np.concatenate(([0.0], np.cumsum(0.5 * (v_l[1:] + v_l[:-1]) * DT)))
    v = np.empty(n)
    x = np.empty(n)
    v[0] = v_l[0]
    x[0] = -_equilibrium_gap(model, v_l[0])
    for k in range(n - 1):
        gap = x_l[k] - x[k]
        a = float(mean_acceleration(model, v[k], gap)) + model.sigma0 * math.sqrt(max(v[k], 0.0)) * rng.normal(
            0.0, math.sqrt(DT))
        v[k + 1] = max(v[k] + DT * a, 0.0)
        x[k + 1] = x[k] + DT * 0.5 * (v[k] + v[k + 1])
    return {"pair_id": np.full(n, pair_id), "t": t + 5.0, "v_leader": v_l, "a_leader": np.gradient(v_l, DT),
            "v_follower": v, "a_follower": np.gradient(v, DT), "gap": x_l - x}


def write_csv(path: Path, pairs: list[dict[str, np.ndarray]], columns: list[str] = COLUMNS) -> Path:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for p in pairs:
            for i in range(len(p["t"])):
                w.writerow([f"{p[c][i]:.6f}" if c != "pair_id" else int(p[c][i]) for c in columns])
    return path


@pytest.fixture(scope="module")
def synthetic_pairs() -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(7)
    means = [5.0, 8.0, 11.0, 14.0, 17.0, 7.0, 10.0, 13.0]
    return [synthetic_pair(100 + i, TRUE, rng, v_mean=m) for i, m in enumerate(means)]


@pytest.fixture(scope="module")
def synthetic_csv(tmp_path_factory: pytest.TempPathFactory, synthetic_pairs: list[dict[str, np.ndarray]]) -> Path:
    return write_csv(tmp_path_factory.mktemp("calib") / "synthetic.csv", synthetic_pairs)


# --- recovery -----------------------------------------------------------------------------------------------


def test_recovers_known_parameters(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])
    # smooth_s = 0: the synthetic accelerations are white (the model's own noise), smoothing would hide them.
    settings = CalibrationSettings(holdout=0.25, seed=3, bootstrap=8, workers=1, smooth_s=0.0, v_min=1.0,
                                   popsize=10, maxiter=80, progress=False)
    res = calibrate(pairs, settings)
    d = res.driver
    # Stated tolerances: 3 % for the optimal-velocity curve, 8 % for beta, 5 % for sigma0. (This seed gives
    # 0.1 %, 0.2 %, 0.2 %, 0.2 % and 1 %: the replay fit sees the accumulated process noise, and sigma0 the
    # small error of the fitted mean.)
    assert d.v0 == pytest.approx(TRUE.v0, rel=0.03)
    assert d.beta == pytest.approx(TRUE.beta, rel=0.08)
    assert d.s_c == pytest.approx(TRUE.s_c, rel=0.03)
    assert d.alpha == pytest.approx(TRUE.alpha, rel=0.03)
    assert d.sigma0 == pytest.approx(TRUE.sigma0, rel=0.05)
    for name, (lo, hi) in res.ci95.items():
        assert lo <= getattr(d, name) * 1.05 and hi >= getattr(d, name) * 0.95, name
    val = res.validation
    assert val is not None
    assert val["fitted"]["gap_rmse"] < val["paper"]["gap_rmse"]
    assert val["fitted"]["nll_per_step"] < val["paper"]["nll_per_step"]
    assert 0.85 <= val["fitted"]["coverage90"] <= 0.95
    assert 0.42 <= val["fitted"]["coverage50"] <= 0.58


def test_sigma0_closed_form_is_the_likelihood_maximum(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])
    samples = one_step_samples(pairs, 0.0, 1.0)
    theta = np.array([TRUE.v0, TRUE.beta, TRUE.s_c, TRUE.alpha])
    closed = estimate_sigma0(theta, samples, DT, "mle")

    def nll(s: float) -> float:
        model = DriverModel(v0=TRUE.v0, beta=TRUE.beta, s_c=TRUE.s_c, alpha=TRUE.alpha, sigma0=s)
        return -float(one_step_loglik(model, samples.v, samples.gap, samples.a_next, DT).sum())

    best = minimize_scalar(nll, bounds=(0.01, 2.0), method="bounded", options={"xatol": 1e-7})
    assert closed == pytest.approx(best.x, rel=1e-4)
    assert closed == pytest.approx(TRUE.sigma0, rel=0.05)
    cov = estimate_sigma0(theta, samples, DT, "coverage90")
    assert cov == pytest.approx(TRUE.sigma0, rel=0.08)  # Gaussian residuals: both estimators agree


def test_one_step_terms_match_a_direct_computation_including_an_empty_pair() -> None:
    rng = np.random.default_rng(4)
    n = 50
    v, gap, a = rng.uniform(2, 15, n), rng.uniform(3, 40, n), rng.normal(0, 1, n)
    index = np.repeat([0, 2, 3], [20, 25, 5])  # pair 1 has no sample (all below v_min, say)
    samples = OneStepSamples(v, gap, a, index, 4, n)
    theta = np.array([[20.0, 1.0, 6.0, 2.0], [15.0, 0.3, 9.0, 1.0], [30.0, 2.0, 20.0, 0.5]] * 4)  # 12 rows: 2 chunks
    got = OneStepTerms(samples, DT)(theta)
    for i, th in enumerate(theta):
        u2 = residuals(th, samples) ** 2 / (v * DT)
        for pair in (0, 2, 3):
            assert got[i, pair] == pytest.approx(u2[index == pair].mean(), rel=1e-12)
        assert got[i, 1] == 0.0
        # the sample-weighted mean over pairs is the in-sample MLE of sigma0^2
        w = OneStepTerms(samples, DT).weights
        assert got[i] @ w / w.sum() == pytest.approx(estimate_sigma0(th, samples, DT, "mle") ** 2, rel=1e-12)


def test_objective_adds_the_profiled_nll_and_zero_counts_drop_pairs(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])
    space = ParamSpace(CalibrationSettings().bounds)
    z = space.z(np.array([[19.0, 0.8, 6.5, 1.8], [22.0, 1.3, 5.0, 2.2]]))

    def objective(ps: list[Pair], weight: float) -> Objective:
        return Objective(TrajectoryTerms(ps, 1.0), space, 1, ps, one_step=OneStepTerms(one_step_samples(ps, 0.0, 1.0),
                                                                                         DT), nll_weight=weight)

    full = objective(pairs, 0.05)
    plain = objective(pairs, 0.0).values(z)
    samples = one_step_samples(pairs, 0.0, 1.0)
    for row, th in zip(range(2), space.theta(z)):
        sigma2 = estimate_sigma0(th, samples, DT, "mle") ** 2
        assert full.values(z)[row] == pytest.approx(plain[row] + 0.05 * 0.5 * math.log(sigma2), rel=1e-12)
    # pair multiplicities 0 on some pairs: the objective of the remaining pairs alone
    keep = np.array([1, 0, 1, 1, 0, 1, 1, 1], dtype=float)
    subset = [p for p, k in zip(pairs, keep) if k]
    np.testing.assert_allclose(full.values(z, keep), objective(subset, 0.05).values(z), rtol=1e-12)


def _heterogeneous_pairs(n: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Drivers that differ in their preferred gaps (s_c from 4 to 9 m), as real drivers do."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        model = DriverModel(v0=TRUE.v0, beta=TRUE.beta, s_c=float(rng.uniform(4.0, 9.0)), alpha=TRUE.alpha,
                            sigma0=TRUE.sigma0)
        out.append(synthetic_pair(200 + i, model, rng, seconds=100.0, v_mean=float(rng.uniform(6.0, 14.0))))
    return out


def test_crossfit_sigma0_sees_driver_differences_that_in_sample_residuals_hide(tmp_path: Path,
                                                                                 synthetic_csv: Path) -> None:
    settings = CalibrationSettings(workers=1, popsize=8, maxiter=40, smooth_s=0.0, progress=False)
    space = ParamSpace(settings.bounds)

    def crossfit(pairs: list[Pair]) -> tuple[float, float, dict]:
        samples = one_step_samples(pairs, 0.0, 1.0)
        obj = Objective(TrajectoryTerms(pairs, 1.0), space, 1, pairs, OneStepTerms(samples, DT), 0.01)
        z = space.z(np.array([TRUE.v0, TRUE.beta, TRUE.s_c, TRUE.alpha]))  # at (near) the optimum
        cf = crossfit_sigma0(obj, z, pairs, samples, DT, 4, 0)
        return cf["sigma0"], estimate_sigma0(space.theta(z), samples, DT, "mle"), cf

    # one driver type: out-of-fold and in-sample residuals agree, both near the true sigma0
    same = load_pairs([synthetic_csv])
    oof, ins, cf = crossfit(same)
    assert oof == pytest.approx(ins, rel=0.05) and oof == pytest.approx(TRUE.sigma0, rel=0.1)
    assert cf["folds"] == 4 and sorted(np.bincount(cf["fold_of_pair"])) == [2, 2, 2, 2]
    # drivers with different gaps: each fold's refit moves away from its held-out drivers, so the
    # out-of-fold spread is larger, and a held-out driver's intervals are the better calibrated
    mixed = load_pairs([write_csv(tmp_path / "mixed.csv", _heterogeneous_pairs(12, 5))])
    res = calibrate(mixed[:8], settings)
    assert res.fit["sigma0"]["estimator"] == "crossfit"
    assert res.driver.sigma0 > 1.05 * res.fit["sigma0"]["in_sample"]
    new = one_step_samples(mixed[8:], 0.0, 1.0)
    th = np.array([res.driver.v0, res.driver.beta, res.driver.s_c, res.driver.alpha])
    u = np.abs(residuals(th, new)) / np.sqrt(new.v * DT)
    cover = {name: float(np.mean(u <= Z90 * s)) for name, s in
             (("crossfit", res.driver.sigma0), ("in_sample", res.fit["sigma0"]["in_sample"]))}
    assert abs(cover["crossfit"] - 0.9) < abs(cover["in_sample"] - 0.9), cover


def test_folds_are_stratified_balanced_and_seeded(synthetic_csv: Path, tmp_path: Path) -> None:
    a = load_pairs([synthetic_csv])
    b = load_pairs([write_csv(tmp_path / "other.csv", _heterogeneous_pairs(5, 1))])
    fold = assign_folds(a + b, 4, 0)
    assert sorted(np.bincount(fold)) == [3, 3, 3, 4]
    assert sorted(np.bincount(fold[:8])) == [2, 2, 2, 2]  # each file dealt over all folds
    assert np.array_equal(fold, assign_folds(a + b, 4, 0))
    assert not np.array_equal(fold, assign_folds(a + b, 4, 1))
    assert assign_folds(a[:3], 5, 0).max() == 2  # never more folds than pairs


def test_pooled_statistics_equal_those_of_the_union(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])
    model = DriverModel(v0=19.0, beta=0.9, s_c=6.3, alpha=1.9, sigma0=0.3)
    whole = evaluate_model(model, pairs, 0.5, 1.0)
    pooled = _pool([evaluate_model(model, pairs[:3], 0.5, 1.0), evaluate_model(model, pairs[3:], 0.5, 1.0)])
    for key, value in whole.items():
        if key == "_per_pair_gap_rmse":
            np.testing.assert_allclose(pooled[key], value, rtol=1e-12)
        else:
            assert pooled[key] == pytest.approx(value, rel=1e-9), key


def test_cross_validation_validates_each_pair_once_with_a_model_that_did_not_see_it(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])
    settings = CalibrationSettings(folds=4, bootstrap=0, workers=1, popsize=8, maxiter=30, smooth_s=0.0,
                                   progress=False)
    res = calibrate(pairs, settings)
    val = res.validation
    assert val is not None and val["scheme"].startswith("4-fold cross-validation")
    assert res.fit["pairs"]["train"] == [p.pair_id for p in pairs]  # the output is fitted on all pairs
    held = [i for f in val["per_fold"] for i in f["validation"]]
    assert sorted(held) == sorted(p.pair_id for p in pairs)
    for f in val["per_fold"]:
        for i in f["validation"]:
            d = res.held_out_models[i]
            assert [d.v0, d.beta, d.s_c, d.alpha, d.sigma0] == [f["driver"][k] for k in
                                                                ("v0", "beta", "s_c", "alpha", "sigma0")]
    # an independent pooled figure: every pair replayed by its own held-out model
    sq, steps, inside, n = 0.0, 0, 0, 0
    for p in pairs:
        m = res.held_out_models[p.pair_id]
        v_sim, gap_sim = _replay_reference(p, m)
        sq += float(((gap_sim - p.gap)[1:] ** 2).sum())
        steps += p.n - 1
        s = one_step_samples([p], 0.0, 1.0)
        z = np.abs(s.a_next - mean_acceleration(m, s.v, s.gap)) / (m.sigma0 * np.sqrt(s.v * DT))
        inside += int((z <= Z90).sum())
        n += z.size
    assert val["fitted"]["gap_rmse"] == pytest.approx(math.sqrt(sq / steps), rel=1e-6)
    assert val["fitted"]["coverage90"] == pytest.approx(inside / n, abs=1e-12)
    assert 0.85 <= val["fitted"]["coverage90"] <= 0.95
    assert val["fitted"]["gap_rmse"] < val["paper"]["gap_rmse"]


# --- the batched replay -----------------------------------------------------------------------------------


def _replay_reference(p: Pair, m: DriverModel) -> tuple[np.ndarray, np.ndarray]:
    """Scalar loop of the documented update, independent of the batched implementation."""
    r_leader = p.leader_rear_position()
    v = np.empty(p.n)
    x = np.empty(p.n)
    v[0], x[0] = p.v_follower[0], 0.0
    for k in range(p.n - 1):
        a = m.beta * (m.v0 / 2 * (math.tanh((r_leader[k] - x[k]) / m.s_c - m.alpha) + math.tanh(m.alpha)) - v[k])
        v[k + 1] = max(v[k] + p.dt * a, 0.0)
        x[k + 1] = x[k] + p.dt * 0.5 * (v[k] + v[k + 1])
    return v, r_leader - x


def test_batched_replay_matches_scalar_reference(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])[:3]
    # pairs of different lengths, so the shrinking of the batch is exercised
    pairs = [pairs[0], Pair(**{**pairs[1].__dict__, **{k: getattr(pairs[1], k)[:700] for k in
                                                        ("t", "v_leader", "v_follower", "gap", "a_leader",
                                                         "a_follower")}}), pairs[2]]
    models = [TRUE, DriverModel(), DriverModel(v0=30.0, beta=0.3, s_c=12.0, alpha=0.5)]
    theta = np.array([[m.v0, m.beta, m.s_c, m.alpha] for m in models])
    batch = TrajectoryBatch(pairs)
    err = batch.errors(theta)
    for i, m in enumerate(models):
        traces = batch.simulate(theta[i])
        for j, p in enumerate(pairs):
            v_ref, g_ref = _replay_reference(p, m)
            np.testing.assert_allclose(traces[j][0], v_ref, rtol=0, atol=1e-9)
            np.testing.assert_allclose(traces[j][1], g_ref, rtol=0, atol=1e-9)
            assert err.gap_sq[i, j] == pytest.approx(float(((g_ref - p.gap)[1:] ** 2).sum()), rel=1e-9)
            assert err.speed_sq[i, j] == pytest.approx(float(((v_ref - p.v_follower)[1:] ** 2).sum()), rel=1e-9)
            assert err.collision[i, j] == pytest.approx(float(np.maximum(-g_ref[1:], 0).sum()), abs=1e-9)


def test_process_pool_gives_the_same_terms(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])[:4]
    space = ParamSpace(CalibrationSettings().bounds)
    z = np.random.default_rng(0).uniform(0.1, 0.9, (6, 4))
    local = Objective(TrajectoryTerms(pairs, 1.0), space, workers=1).terms(z)
    pooled = Objective(TrajectoryTerms(pairs, 1.0), space, workers=2, pairs=pairs)
    try:
        np.testing.assert_allclose(pooled.terms(z), local, rtol=1e-12)
    finally:
        pooled.close()


class _QuadraticTerms:
    """Per-pair terms (z - c_p)^T A (z - c_p): a re-weighted sum is minimised at the weighted mean of c_p."""

    def __init__(self, centres: np.ndarray) -> None:
        self.centres = centres
        self.a = np.array([[2.0, 0.5, 0, 0], [0.5, 1.0, 0, 0], [0, 0, 3.0, 0], [0, 0, 0, 0.5]])

    def terms(self, z: np.ndarray) -> np.ndarray:
        d = z[:, None, :] - self.centres[None, :, :]
        return np.einsum("mpi,ij,mpj->mp", d, self.a, d)

    def values(self, z: np.ndarray, counts: np.ndarray) -> np.ndarray:
        return np.einsum("mp,mp->m", self.terms(z), counts) / counts.sum(axis=1)


def test_batched_newton_refits_every_replicate_including_at_bounds() -> None:
    rng = np.random.default_rng(1)
    centres = rng.uniform(0.2, 0.8, (5, 4))
    centres[:, 3] = 1.3  # the optimum of the last coordinate lies outside the box: the refit must reach 1
    weights = rng.integers(0, 3, (6, 5)).astype(float) + np.eye(6, 5)
    z, _ = batched_newton(_QuadraticTerms(centres), weights, np.full(4, 0.5), iters=10)  # type: ignore[arg-type]
    # With the last coordinate at its bound and A block-diagonal, the others sit at the weighted mean.
    expected = weights @ centres / weights.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(z[:, :3], expected[:, :3], atol=1e-4)
    np.testing.assert_allclose(z[:, 3], 1.0)


def test_split_is_by_pair_stratified_and_seeded(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv])
    train, val = split_pairs(pairs, 0.25, 0)
    assert len(val) == 2 and len(train) == 6
    assert not {p.pair_id for p in train} & {p.pair_id for p in val}
    assert [p.pair_id for p in split_pairs(pairs, 0.25, 0)[1]] == [p.pair_id for p in val]
    assert split_pairs(pairs, 0.0, 0)[1] == []


# --- loading ------------------------------------------------------------------------------------------------


def test_load_pairs_selects_and_validates(synthetic_csv: Path) -> None:
    pairs = load_pairs([synthetic_csv], [103, 101])
    assert [p.pair_id for p in pairs] == [103, 101]
    p = pairs[0]
    assert p.dt == pytest.approx(DT)
    assert p.n == len(p.t) == len(p.gap) == len(p.v_leader)
    assert np.all(np.isfinite(p.gap)) and p.gap.min() >= 0
    np.testing.assert_allclose(p.leader_rear_position()[0], p.gap[0])
    assert parse_pair_ids("2-4, 6,46-47") == [2, 3, 4, 6, 46, 47]


def _bad(tmp_path: Path, name: str, pairs: list[dict[str, np.ndarray]], columns: list[str] = COLUMNS) -> Path:
    return write_csv(tmp_path / name, pairs, columns)


def _cli_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    rc = main(["calibrate", "--no-progress", *argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture()
def one_pair(synthetic_pairs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: v[:400].copy() for k, v in synthetic_pairs[1].items()}


def test_missing_column_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                one_pair: dict[str, np.ndarray]) -> None:
    path = _bad(tmp_path, "nogap.csv", [one_pair], [c for c in COLUMNS if c != "gap"])
    line = _cli_error(capsys, ["--data", str(path), "--out", str(tmp_path / "p.json")])
    assert "column gap" in line and "missing" in line


def test_time_not_monotonic_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    one_pair: dict[str, np.ndarray]) -> None:
    one_pair["t"][200], one_pair["t"][201] = one_pair["t"][201], one_pair["t"][200]
    line = _cli_error(capsys, ["--data", str(_bad(tmp_path, "t.csv", [one_pair])), "--out", str(tmp_path / "p.json")])
    assert "pair 101" in line and "column t" in line and "not increasing" in line


def test_nan_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], one_pair: dict[str, np.ndarray]) -> None:
    one_pair["v_follower"][17] = np.nan
    line = _cli_error(capsys, ["--data", str(_bad(tmp_path, "nan.csv", [one_pair])), "--out", str(tmp_path / "p.json")])
    assert "column v_follower" in line and "NaN" in line and "pair 101" in line


def test_speeds_in_kmh_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                              one_pair: dict[str, np.ndarray]) -> None:
    fast = {**one_pair, "v_leader": one_pair["v_leader"] * 3.6 + 30.0, "v_follower": one_pair["v_follower"] * 3.6}
    line = _cli_error(capsys, ["--data", str(_bad(tmp_path, "kmh.csv", [fast])), "--out", str(tmp_path / "p.json")])
    assert "km/h" in line and "v_leader" in line
    # Slow traffic in km/h stays below 50 "m/s": the gap-rate consistency check catches it.
    slow = {**one_pair, "v_leader": one_pair["v_leader"] * 3.6, "v_follower": one_pair["v_follower"] * 3.6}
    assert slow["v_leader"].max() < 50
    line = _cli_error(capsys, ["--data", str(_bad(tmp_path, "kmh2.csv", [slow])), "--out", str(tmp_path / "p.json")])
    assert "km/h" in line and "pair 101" in line


def test_empty_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    line = _cli_error(capsys, ["--data", str(empty), "--out", str(tmp_path / "p.json")])
    assert "empty file" in line
    header_only = tmp_path / "header.csv"
    header_only.write_text(",".join(COLUMNS) + "\n")
    assert "empty file" in _cli_error(capsys, ["--data", str(header_only), "--out", str(tmp_path / "p.json")])


def test_unknown_pair_id_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], synthetic_csv: Path) -> None:
    line = _cli_error(capsys, ["--data", str(synthetic_csv), "--pairs", "101,999", "--out", str(tmp_path / "p.json")])
    assert "--pairs" in line and "999" in line and "100-107" in line


def test_missing_file_and_bad_options_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             synthetic_csv: Path) -> None:
    assert "not found" in _cli_error(capsys, ["--data", str(tmp_path / "nope.csv")])
    assert "--holdout" in _cli_error(capsys, ["--data", str(synthetic_csv), "--holdout", "1.5"])
    assert "--folds" in _cli_error(capsys, ["--data", str(synthetic_csv), "--folds", "1"])
    assert "--inner-folds" in _cli_error(capsys, ["--data", str(synthetic_csv), "--inner-folds", "1"])
    assert "--nll-weight" in _cli_error(capsys, ["--data", str(synthetic_csv), "--nll-weight", "nan"])


# --- the CLI end to end ---------------------------------------------------------------------------------


def test_cli_writes_params_that_load_driver_params_accepts(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                           synthetic_csv: Path) -> None:
    out = tmp_path / "params.json"
    plots = tmp_path / "plots"
    rc = main(["calibrate", "--data", str(synthetic_csv), "--pairs", "100-105", "--out", str(out), "--json",
               "--plot", str(plots), "--maxiter", "8", "--popsize", "6", "--bootstrap", "3", "--workers", "1",
               "--smooth", "0"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    printed = json.loads(captured.out)
    stored = json.loads(out.read_text())
    assert printed == stored
    assert set(stored) == {"driver", "ci95", "fit", "validation"}
    assert set(stored["driver"]) == {"v0", "beta", "s_c", "alpha", "sigma0"}
    assert set(stored["ci95"]) == set(stored["driver"])
    assert stored["fit"]["method"] == "de"
    assert set(stored["validation"]) >= {"fitted", "paper", "pairs"}
    for side in ("fitted", "paper"):
        assert set(stored["validation"][side]) >= {"gap_rmse", "speed_rmse", "nll_per_step", "coverage50",
                                                   "coverage90"}
    config = load_driver_params(out)
    assert config.driver.beta == pytest.approx(stored["driver"]["beta"])
    assert config.driver.sigma0 == pytest.approx(stored["driver"]["sigma0"])
    assert config.driver.intervals == DriverModel().intervals
    pngs = sorted(plots.glob("*.png"))
    assert [p.name for p in pngs] == ["replay_gap_speed.png", "residuals.png"]
    assert all(p.stat().st_size > 10_000 for p in pngs)


def test_cli_method_mle_gives_the_one_step_fit(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               synthetic_csv: Path) -> None:
    out = tmp_path / "mle.json"
    rc = main(["calibrate", "--data", str(synthetic_csv), "--method", "mle", "--out", str(out), "--bootstrap", "0",
               "--maxiter", "60", "--popsize", "8", "--smooth", "0", "--no-progress", "--holdout", "0"])
    assert rc == 0, capsys.readouterr().err
    stored = json.loads(out.read_text())
    assert stored["validation"] is None and stored["ci95"] == {}
    # Synthetic data follow the model exactly, so the one-step MLE is consistent here too.
    assert stored["driver"]["beta"] == pytest.approx(TRUE.beta, rel=0.15)
    assert stored["driver"]["sigma0"] == pytest.approx(TRUE.sigma0, rel=0.05)


# --- the leader-model family: multi-step predictive fit (issue 11) --------------------------------------------

from hil_sim import calib_family as fam  # noqa: E402
from sdhl_runtime.config import CALIBRATED_PARAMS, MODELS  # noqa: E402
from sdhl_runtime.driver_model import branch_moments  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FVDM_TRUE = DriverModel(model="fvdm", v0=22.0, beta=0.4, s_c=8.0, alpha=2.0, lam=0.6, sigma0=0.3)
OU_TRUE = DriverModel(model="ou_fvdm", v0=22.0, beta=0.3, s_c=8.0, alpha=2.0, lam=0.8, tau_r=1.5, sigma0=0.15)


def family_pair(pair_id: int, model: DriverModel, rng: np.random.Generator, v_hv: float,
                seconds: float = 120.0) -> dict[str, np.ndarray]:
    """A leader driven by ``model`` itself (the tree's recursion with Gaussian noise) behind a vehicle at the
    constant speed ``v_hv``, starting 40 % off its equilibrium gap so that the transient excites the model."""
    n = int(round(seconds / DT)) + 1
    v, s, a = np.empty(n), np.empty(n), np.zeros(n)
    v[0], s[0] = v_hv * 0.8, _equilibrium_gap(model, v_hv) * rng.choice([0.6, 1.4])
    for k in range(n - 1):
        mean, sd = branch_moments(model, v[k], s[k], DT, a[k], v_hv - v[k], -5.0, 3.0)
        a[k + 1] = mean + sd * rng.normal()
        s[k + 1] = s[k] + DT * (v_hv - v[k])
        v[k + 1] = max(v[k] + DT * a[k + 1], 0.0)
    v_l = np.full(n, v_hv)
    return {"pair_id": np.full(n, pair_id), "t": np.arange(n) * DT, "v_leader": v_l, "a_leader": 0 * v_l,
            "v_follower": v, "a_follower": a, "gap": s}


def _family_pairs(model: DriverModel, seed: int) -> list[Pair]:
    rng = np.random.default_rng(seed)
    out = []
    for i, v_hv in enumerate([4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 7.0, 11.0, 15.0, 19.0]):
        d = family_pair(200 + i, model, rng, v_hv)
        out.append(Pair(int(d["pair_id"][0]), "synthetic_family.csv", d["t"], d["v_leader"], d["v_follower"],
                        d["gap"], d["a_leader"], d["a_follower"]))
    return out


# The backward difference (a 0.1 s window) recovers the simulated acceleration exactly (v' = v + dt a'), and the
# simulated records have no measurement noise, so the measurement-noise floor is set far below the model's spread.
EXACT_A = fam.FamilySettings(accel_window_s=0.1, stride=4, progress=False, maxiter=200, obs_sd_v=1e-4,
                             obs_sd_s=1e-4)


@pytest.mark.parametrize("truth", [FVDM_TRUE, OU_TRUE], ids=["fvdm", "ou_fvdm"])
def test_family_recovers_the_parameters_of_the_model_that_made_the_data(truth: DriverModel) -> None:
    pairs = _family_pairs(truth, 3)
    st = fam.prediction_starts(pairs, 10, EXACT_A.stride, EXACT_A.v_min, EXACT_A.accel_window_s)
    fit = fam.fit_model(truth.model, st, EXACT_A, DT)
    got = fit["params"]
    assert got["sigma0"] == pytest.approx(truth.sigma0, rel=0.08)
    assert got["lam"] == pytest.approx(truth.lam, rel=0.25)
    assert got["beta"] == pytest.approx(truth.beta, rel=0.35)
    if truth.model == "ou_fvdm":
        assert got["tau_r"] == pytest.approx(truth.tau_r, rel=0.2)
    # the HV drove at a constant speed: the fit finds no HV motion (sigma_hv at its lower bound, 0.005)
    assert got["sigma_hv"] < 0.02
    # the curve itself: the fitted optimal velocity at the gaps the data visited
    gaps = np.linspace(np.percentile(st.s, 10), np.percentile(st.s, 90), 20)
    fitted = DriverModel(v0=got["v0"], s_c=got["s_c"], alpha=got["alpha"])
    assert np.abs(optimal_velocity(fitted, gaps) - optimal_velocity(truth, gaps)).max() < 1.0
    # and the truth scores no better than the fit on its own objective (the optimiser found the optimum)
    space = fam.Space(truth.model)
    f_true = fam.objective_values(truth.model, space, space.z({n: getattr(truth, n) for n in space.names}), st,
                                  EXACT_A, DT)
    assert fit["objective"] <= float(f_true[0]) + 1e-4


# the same driver with the flat spread: sigma0 sqrt(dt) at every speed, about OU_TRUE's at 12 m/s
OU_FLAT = dataclasses.replace(OU_TRUE, spread="flat", sigma0=0.5)


@pytest.mark.parametrize("truth", [OU_FLAT, OU_TRUE], ids=["flat", "sqrt_v"])
def test_the_family_fit_tells_the_spread_of_the_driver_that_made_the_data(truth: DriverModel) -> None:
    """Leaders behind HVs at 4-19 m/s: the fit with the spread that made the data has the lower objective, and
    the flat fit recovers its sigma0."""
    pairs = _family_pairs(truth, 3)
    st = fam.prediction_starts(pairs, 10, EXACT_A.stride, EXACT_A.v_min, EXACT_A.accel_window_s)
    fits = {spread: fam.fit_model("ou_fvdm", st, dataclasses.replace(EXACT_A, spread=spread), DT)
            for spread in ("sqrt_v", "flat")}
    other = "sqrt_v" if truth.spread == "flat" else "flat"
    assert fits[truth.spread]["objective"] < fits[other]["objective"] - 0.01
    if truth.spread == "flat":
        assert fits["flat"]["params"]["sigma0"] == pytest.approx(truth.sigma0, rel=0.08)
        assert fits["flat"]["params"]["tau_r"] == pytest.approx(truth.tau_r, rel=0.2)


def _monte_carlo(model: DriverModel, v: float, s: float, a: float, v_hv: float, a_hv: float, n: int, k: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """k-step-ahead samples of (v, s) of the tree's recursion, drawn with the scalar branch_moments. The leader's
    model sees the HV's forecast (its measured acceleration ``a_hv`` decaying as ``exp(-k dt / tau_hv)``, held at
    ``v_hv`` without ``tau_hv``, as in the tree); the gap moves with the HV's speed, that forecast plus a random
    walk of step sd ``sigma_hv sqrt(dt)``."""
    rho = math.exp(-DT / model.tau_hv) if model.tau_hv > 0 else 0.0
    vs, ss = np.empty(n), np.empty(n)
    for i in range(n):
        vi, si, ai, hv, fc, ah = v, s, a, v_hv, v_hv, (a_hv if model.tau_hv > 0 else 0.0)
        for _ in range(k):
            mean, sd = branch_moments(model, vi, si, DT, ai, fc - vi, -5.0, 3.0)
            ai = mean + sd * rng.normal()
            si = si + DT * (hv - vi)
            vi = max(vi + DT * ai, 0.0)
            hv = hv + DT * ah + model.sigma_hv * math.sqrt(DT) * rng.normal()
            fc += DT * ah
            ah *= rho
        vs[i], ss[i] = vi, si
    return vs, ss


@pytest.mark.parametrize("model", [FVDM_TRUE, OU_TRUE, DriverModel(v0=22.0, beta=0.4, s_c=8.0, alpha=2.0,
                                                                   sigma0=0.3),
                                   dataclasses.replace(OU_TRUE, sigma_hv=0.4),
                                   dataclasses.replace(OU_TRUE, sigma_hv=0.3, tau_hv=0.8), OU_FLAT],
                         ids=["fvdm", "ou_fvdm", "paper", "ou_fvdm-with-hv", "ou_fvdm-with-hv-accel", "ou_fvdm-flat"])
def test_predictive_moments_match_a_monte_carlo_of_the_same_model(model: DriverModel) -> None:
    rng = np.random.default_rng(11)
    # (v, s, a, v_HV, a_HV): the HV braking hard behind the first start, speeding up in front of the second
    states = [(10.0, _equilibrium_gap(model, 10.0) + 3.0, 0.4, 11.0, -4.0),
              (15.0, _equilibrium_gap(model, 15.0) - 4.0, -0.5, 14.0, 1.2)]
    st = fam.Starts(*(np.array([x[i] for x in states]) for i in range(5)), np.zeros((10, 2)), np.zeros((10, 2)),
                    np.zeros(2, dtype=int), 2)
    names = fam.PARAMS[model.model] if model.tau_hv > 0 else [p for p in fam.PARAMS[model.model] if p != "tau_hv"]
    vals = {n: np.array([getattr(model, n)]) for n in names}
    mo = fam.predict(model.model, vals, st, 10, DT, model.spread)
    n = 4000
    for j, (v, s, a, v_hv, a_hv) in enumerate(states):
        for k in (5, 10):
            vs, ss = _monte_carlo(model, v, s, a, v_hv, a_hv, n, k, rng)
            sd_v, sd_s = vs.std(ddof=1), ss.std(ddof=1)
            assert mo.mv[k - 1, 0, j] == pytest.approx(vs.mean(), abs=4 * sd_v / math.sqrt(n) + 2e-3)
            assert mo.ms[k - 1, 0, j] == pytest.approx(ss.mean(), abs=4 * sd_s / math.sqrt(n) + 2e-3)
            # the standard deviation of a sample sd is about sd / sqrt(2 n): 4 of them is 4.5 %
            assert math.sqrt(mo.pvv[k - 1, 0, j]) == pytest.approx(sd_v, rel=0.05)
            assert math.sqrt(mo.pss[k - 1, 0, j]) == pytest.approx(sd_s, rel=0.05)
            corr = np.corrcoef(vs, ss)[0, 1]
            assert mo.pvs[k - 1, 0, j] / math.sqrt(mo.pvv[k - 1, 0, j] * mo.pss[k - 1, 0, j]) == pytest.approx(
                corr, abs=0.05)


def test_constant_acceleration_floor_matches_its_closed_form() -> None:
    """Mean a' = a, the acceleration a random walk with step sd sigma sqrt(v dt): v_k and s_k are linear in the
    steps e_0..e_{k-1}, with coefficients dt (k - i) and -dt^2 (k - 1 - i)(k - i) / 2."""
    rng = np.random.default_rng(5)
    n, sigma = 300, 0.2
    v, a = rng.uniform(3.0, 20.0, n), rng.uniform(-1.0, 1.0, n)
    s, v_hv = rng.uniform(5.0, 40.0, n), v + rng.uniform(-2.0, 2.0, n)
    V, S = np.empty((10, n)), np.empty((10, n))
    mv, ms, sv, ss = (np.empty((10, n)) for _ in range(4))
    for k in range(1, 11):
        i = np.arange(k)
        v_bar = v[None, :] + DT * a[None, :] * i[:, None]  # mean speed before step i (positive here)
        var_e = sigma**2 * DT * v_bar
        mv[k - 1] = v + k * DT * a
        ms[k - 1] = s + DT * (k * (v_hv - v) - DT * a * k * (k - 1) / 2)
        sv[k - 1] = np.sqrt(np.sum((DT * (k - i))[:, None] ** 2 * var_e, axis=0))
        ss[k - 1] = np.sqrt(np.sum((DT**2 * (k - 1 - i) * (k - i) / 2)[:, None] ** 2 * var_e, axis=0))
        V[k - 1] = mv[k - 1] + rng.normal(0.0, 0.3, n)
        S[k - 1] = ms[k - 1] + rng.normal(0.0, 0.2, n)
    st = fam.Starts(v, s, a, v_hv, np.zeros(n), V, S, np.zeros(n, dtype=int), n)
    mo = fam.predict(fam.FLOOR, {"sigma0": np.array([sigma])}, st, 10, DT)
    assert np.allclose(mo.mv[:, 0], mv) and np.allclose(mo.ms[:, 0], ms)
    assert np.allclose(np.sqrt(mo.pvv[:, 0]), sv) and np.allclose(np.sqrt(mo.pss[:, 0]), ss)
    obs_v, obs_s = 0.02, 0.02
    sc = fam.scores(mo, st, obs_v, obs_s)
    tv, ts = np.sqrt(sv**2 + obs_v**2), np.sqrt(ss**2 + obs_s**2)
    for k in (5, 10):
        j = k - 1
        assert fam.at_step(sc, "rmse_gap", k) == pytest.approx(math.sqrt(np.mean((S[j] - ms[j]) ** 2)))
        assert fam.at_step(sc, "rmse_speed", k) == pytest.approx(math.sqrt(np.mean((V[j] - mv[j]) ** 2)))
        assert fam.at_step(sc, "cov90_gap", k) == pytest.approx(np.mean(np.abs(S[j] - ms[j]) <= 1.6448536 * ts[j]))
        assert fam.at_step(sc, "cov50_speed", k) == pytest.approx(np.mean(np.abs(V[j] - mv[j]) <= 0.6744898 * tv[j]))
        assert fam.at_step(sc, "nll_gap", k) == pytest.approx(-np.mean(norm_logpdf(S[j], ms[j], ts[j])))


def norm_logpdf(x: np.ndarray, mu: np.ndarray, sd: np.ndarray) -> np.ndarray:
    from scipy.stats import norm

    return norm.logpdf(x, mu, sd)


def test_causal_acceleration_uses_no_future_sample() -> None:
    v = np.cumsum(np.random.default_rng(1).normal(size=200))
    a = fam.causal_acceleration(v, DT, 0.5)
    w = v.copy()
    w[120:] += 50.0  # change the future of sample 119
    assert fam.causal_acceleration(w, DT, 0.5)[119] == a[119]
    ramp = 2.0 + 1.5 * np.arange(50) * DT
    assert np.allclose(fam.causal_acceleration(ramp, DT, 0.5)[5:], 1.5)
    assert np.isnan(a[:5]).all()


def test_family_cli_writes_params_with_provenance_and_scores(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                             ) -> None:
    pairs = _family_pairs(OU_TRUE, 9)[::2]
    path = write_csv(tmp_path / "ou.csv", [{"pair_id": np.full(p.n, p.pair_id), "t": p.t, "v_leader": p.v_leader,
                                            "a_leader": p.a_leader, "v_follower": p.v_follower,
                                            "a_follower": p.a_follower, "gap": p.gap} for p in pairs])
    out = tmp_path / "ou.json"
    rc = main(["calibrate", "--data", str(path), "--model", "ou_fvdm", "--folds", "2", "--out", str(out),
               "--no-progress", "--plot", str(tmp_path), "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    stored = json.loads(out.read_text())
    assert stored == json.loads(captured.out)
    assert stored["driver"]["model"] == "ou_fvdm" and stored["driver"]["branching"] == "gauss_hermite"
    assert set(stored["scores"]["cross_validated"]) == {"ou_fvdm", "const_accel"}
    assert {"command", "data", "pairs", "code_version", "date"} <= set(stored["provenance"])
    # the model that made the data beats holding the acceleration, out of sample
    cv = stored["scores"]["cross_validated"]
    assert cv["ou_fvdm"]["nll_joint@1s"] < cv["const_accel"]["nll_joint@1s"]
    assert cv["ou_fvdm"]["rmse_speed@1s"] < cv["const_accel"]["rmse_speed@1s"]
    assert 0.85 <= cv["ou_fvdm"]["cov90_speed@1s"] <= 0.95
    config = load_driver_params(out)
    assert config.driver.model == "ou_fvdm" and config.driver.tau_r == pytest.approx(stored["driver"]["tau_r"])
    # the controller settings the shipped file carries too
    assert config.weights.node_weight == "per_depth" and config.weights.M == 100.0
    assert (tmp_path / "family.png").stat().st_size > 20_000
    assert config.driver.spread == "sqrt_v" and "spread" not in stored["driver"]


def test_family_cli_writes_the_flat_spread_it_fitted(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pairs = _family_pairs(OU_FLAT, 9)[::2]
    path = write_csv(tmp_path / "flat.csv", [{"pair_id": np.full(p.n, p.pair_id), "t": p.t, "v_leader": p.v_leader,
                                              "a_leader": p.a_leader, "v_follower": p.v_follower,
                                              "a_follower": p.a_follower, "gap": p.gap} for p in pairs])
    out = tmp_path / "flat.json"
    rc = main(["calibrate", "--data", str(path), "--model", "ou_fvdm", "--spread", "flat", "--folds", "2",
               "--out", str(out), "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "spread flat" in captured.out.splitlines()[0]
    stored = json.loads(out.read_text())
    assert stored["driver"]["spread"] == "flat" and stored["family"]["settings"]["spread"] == "flat"
    config = load_driver_params(out)
    assert config.driver.spread == "flat"
    assert config.driver.sigma0 == pytest.approx(OU_FLAT.sigma0, rel=0.15)
    cv = stored["scores"]["cross_validated"]
    assert 0.85 <= cv["ou_fvdm"]["cov90_speed@1s"] <= 0.95
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--data", str(path), "--model", "ou_fvdm", "--spread", "wide"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1 and "--spread" in err, err


def test_family_cli_rejects_an_unknown_model(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             synthetic_csv: Path) -> None:
    line = _cli_error(capsys, ["--data", str(synthetic_csv), "--model", "nope", "--out", str(tmp_path / "p.json")])
    assert "--model" in line and "ou_fvdm" in line and "nope" in line
    line = _cli_error(capsys, ["--data", str(synthetic_csv), "--model", "fvdm", "--stride", "0",
                               "--out", str(tmp_path / "p.json")])
    assert "--stride" in line


def test_shipped_calibrated_params_load_and_carry_their_provenance() -> None:
    config = load_driver_params("calibrated")
    d = config.driver
    assert d.model in MODELS and d.branching == "gauss_hermite"
    # a Gauss-Hermite tree is thin at depth: the shipped controller weighs every depth as a whole, and with that
    # carries the hinge at a tenth of Table 2's weight
    assert config.weights.node_weight == "per_depth" and config.weights.M == 100.0
    stored = json.loads(CALIBRATED_PARAMS.read_text())
    assert stored["driver"]["sigma0"] == d.sigma0
    prov = stored["provenance"]
    assert {"command", "data", "pairs", "code_version", "date"} <= set(prov)
    assert "--model all" in prov["command"]
    assert len(prov["pairs"]) == 126
    assert stored["scores"]["chosen"] == d.model
    assert {"const_accel", d.model} <= set(stored["scores"]["cross_validated"])


@pytest.mark.skipif(not (SHARED / "ngsim_i80_precise_pairs.csv").exists(), reason="../shared/data absent")
def test_real_starts_are_the_recorded_follower_behind_the_recorded_leader() -> None:
    pairs = load_pairs([SHARED / "ngsim_i80_precise_pairs.csv"], [46, 47])
    st = fam.prediction_starts(pairs, 10, 10, 1.0, 0.5)
    p = pairs[0]
    i = int(np.flatnonzero(np.isclose(p.v_follower, st.v[0]) & np.isclose(p.gap, st.s[0]))[0])
    assert st.v_hv[0] == p.v_leader[i] and np.allclose(st.V[:, 0], p.v_follower[i + 1:i + 11])
    assert np.allclose(st.S[:, 0], p.gap[i + 1:i + 11])
    assert (st.v >= 1.0).all() and np.isfinite(st.a).all()


def test_the_leaders_acceleration_at_a_start_is_its_broadcast_one_or_the_causal_slope() -> None:
    """By default the family is fitted on the 0.5 s least-squares slope of the leader's speed; ``broadcast`` takes
    the file's acceleration column (what the leader broadcasts and the node feeds the tree) instead. The starts are
    the same either way, and a bad choice is a one-line error."""
    t = np.arange(300) * DT
    v = 12.0 + 2.0 * np.sin(0.3 * t)
    a_imu = 0.6 * np.cos(0.3 * t) + 0.05 * np.sin(7.0 * t)  # the speed's derivative plus a ripple only the IMU sees
    pair = Pair(9, "synthetic.csv", t, np.full_like(t, 14.0), v, 30.0 + 0.0 * t, 0.0 * t, a_imu)
    broadcast = fam.prediction_starts([pair], 10, 5, 1.0, 0.5, "broadcast")
    causal = fam.prediction_starts([pair], 10, 5, 1.0, 0.5)
    assert broadcast.n == causal.n > 40 and np.array_equal(broadcast.v, causal.v)
    idx = [int(np.flatnonzero(np.isclose(v, x))[0]) for x in broadcast.v[:10]]
    assert np.array_equal(broadcast.a[:10], a_imu[idx])
    np.testing.assert_allclose(causal.a[:10], fam.causal_acceleration(v, DT, 0.5)[idx])
    assert np.abs(causal.a - broadcast.a).max() > 0.04  # the slope lags the speed's derivative by 0.25 s
    assert fam.FamilySettings(progress=False).leader_accel == "causal"
    with pytest.raises(ConfigError, match="--leader-accel"):
        fam.FamilySettings(leader_accel="filtered")


def test_choice_prefers_the_model_that_beats_the_floor_on_more_criteria() -> None:
    def cv(rmse_gap: float, nll: float, cov: float) -> dict[str, Any]:
        per_k = {key: [0.5] * 10 for key in ("rmse_speed", "nll_gap", "cov50_speed", "cov50_gap")}
        per_k.update(rmse_gap=[rmse_gap] * 10, nll_joint=[nll] * 10, cov90_speed=[cov] * 10, cov90_gap=[cov] * 10)
        return {"per_k": per_k}

    # "wide" is closest to 0.90 coverage but beats the floor on nothing; "ou" beats it on NLL only
    chosen, verdicts = fam.choose_model({"wide": cv(0.70, 2.4, 0.92), "ou_fvdm": cv(0.24, 1.2, 0.75),
                                         "const_accel": cv(0.23, 1.4, 0.8)})
    assert chosen == "ou_fvdm"
    assert verdicts["ou_fvdm"]["beats_floor_nll_1s"] and not verdicts["ou_fvdm"]["beats_floor_gap_rmse_1s"]
    assert verdicts["wide"]["cov90_in_0.85_0.95"] and not verdicts["ou_fvdm"]["cov90_in_0.85_0.95"]
    assert fam.choose_model({"a": cv(0.2, 1.0, 0.9), "b": cv(0.2, 0.9, 0.9), "const_accel": cv(0.3, 1.4, 0.8)})[0] \
        == "b"


def test_the_nodes_hv_acceleration_is_the_calibrations_causal_acceleration() -> None:
    """The HV's acceleration the node measures (driver_model.WindowSlope over HV_ACCEL_WINDOW_S, at the frames'
    arrival times) is the one the family is fitted with (calib_family.causal_acceleration, a Savitzky-Golay
    derivative on the record's grid); a non-finite sample, a pause or a jump (another car) restarts it."""
    from sdhl_runtime.driver_model import HV_ACCEL_WINDOW_S, WindowSlope

    rng = np.random.default_rng(3)
    v = 15.0 + np.cumsum(rng.normal(0.0, 0.05, 200))
    want = fam.causal_acceleration(v, DT, HV_ACCEL_WINDOW_S)
    est = WindowSlope()
    got = []
    for i, x in enumerate(v):
        est.update(i * DT + 7.0, float(x))
        got.append(np.nan if est.value is None else est.value)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    # last_rate (the safety layer's one-period confirmation of a V2V brake) is the difference of the last two samples
    assert est.last_rate == pytest.approx((v[-1] - v[-2]) / DT, rel=1e-9)
    for bad in ((20.0 * DT + 7.0 + 0.5, 15.0), (21.0 * DT + 7.0 + 0.5, 25.0), (22.0 * DT + 7.0 + 0.5, math.nan)):
        est.update(*bad)
        assert est.value is None and est.last_rate is None
