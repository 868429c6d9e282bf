"""The campaigns' shared pieces: the atomic writer, the process pool, the typed run-metric keys, and the old flat
``hil_sim.<module>`` names (aliases of the moved modules)."""

from __future__ import annotations

import importlib
import json
import os

import pytest

from hil_sim.campaigns.run_metrics import (
    ACCEL_RANGE,
    MIN_GAP,
    MIN_TTC,
    OSCILLATION_TRANSFER,
    RUN_SCALARS,
    MetricKey,
    RunMetrics,
    prediction,
)
from hil_sim.jobs import ProcessPool, atomic_open, temp_path, write_json_atomic, write_text_atomic


def test_atomic_writer_replaces_whole_files_and_leaves_nothing_on_failure(tmp_path):
    path = tmp_path / "metrics.json"
    write_json_atomic(path, {"a": 1}, fsync=True)
    assert json.loads(path.read_text()) == {"a": 1}
    assert temp_path(path).name == f".metrics.json.{os.getpid()}.tmp" and temp_path(path).parent == tmp_path
    with pytest.raises(RuntimeError):
        with atomic_open(path) as fh:
            fh.write("{half")
            raise RuntimeError("killed mid-write")
    assert json.loads(path.read_text()) == {"a": 1}  # the old file, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    write_text_atomic(path, "x\n")
    assert path.read_text() == "x\n"
    with pytest.raises(ValueError):
        write_json_atomic(path, {"nan": float("nan")})  # allow_nan=False, as the campaigns' JSON always was
    assert path.read_text() == "x\n"


def test_process_pool_runs_in_spawned_workers_and_stops():
    with ProcessPool(1) as pool:
        futures = [pool.submit(os.getpid) for _ in range(3)]
        pids = {f.result() for f in pool.as_completed(futures)}
        assert pids and os.getpid() not in pids
        more = [pool.submit(abs, -k) for k in range(50)]
        done = pool.stop(more)  # cancels what has not started, waits for nothing without announce
        assert all(f.done() for f in done)


def test_metric_keys_are_the_json_keys():
    assert str(ACCEL_RANGE.f(1)) == "accel_range.f1" and str(MIN_GAP.min) == "min_gap.min"
    assert str(OSCILLATION_TRANSFER) == "oscillation_transfer"
    assert str(prediction("nll_1s", "v_leader")) == "prediction.nll_1s.v_leader"
    for s in RUN_SCALARS:
        assert MetricKey.parse(str(s.key)) == s.key
    assert ACCEL_RANGE.f(2).follower == 2 and MIN_GAP.min.follower is None
    assert len({s.key for s in RUN_SCALARS}) == len(RUN_SCALARS)


def test_run_metrics_by_typed_key():
    m = RunMetrics.of({"accel_range": [1.5, 0.5], "min_ttc": [None, 1.9], "min_gap": [7.0, None],
                       "oscillation_transfer": [0.8]})
    assert m[ACCEL_RANGE.f(1)] == 1.5 and m[ACCEL_RANGE.f(2)] == 0.5
    assert m[MIN_TTC.min] == 1.9  # a follower whose gap never closed does not count
    assert m[MIN_GAP.min] is None  # a missing follower value may be the minimum
    assert m[OSCILLATION_TRANSFER] == 0.8
    assert m.as_dict()["accel_range.f1"] == 1.5 and list(m.as_dict()) == [str(s.key) for s in RUN_SCALARS]


@pytest.mark.parametrize("old, new", [("evaluate", "campaigns.evaluate"), ("sil", "harness.sil"),
                                      ("world", "traffic.world"), ("report", "reports.report"),
                                      ("calibration", "calib.calibration"), ("corpus", "campaigns.corpus")])
def test_the_old_flat_names_are_the_moved_modules(old, new):
    assert importlib.import_module(f"hil_sim.{old}") is importlib.import_module(f"hil_sim.{new}")
