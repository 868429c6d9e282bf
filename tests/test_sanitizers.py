"""The generated C under AddressSanitizer and UndefinedBehaviorSanitizer, as a plain program (the batch driver),
on a sample of states: the kink sweep, random states, standstill, every tree size the tests use, and the
backup path (DAQP, which allocates) forced by an interior-point iteration cap. Zero reports, and the same
answers as the optimised library."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from codegen.generate import build_driver
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.solver import IN_PLAN, INFO_LEN, INFO_STATUS, driver_vector, write_driver, write_input

from _solvers import controller
from test_controller import KINK_STATE, STATES, _kink_sweep

SAN_FLAGS = ("-O1", "-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer")


def _sanitizer_available(tmp_path) -> bool:
    probe = tmp_path / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    return subprocess.run(["gcc", *SAN_FLAGS, str(probe), "-o", str(tmp_path / "probe")],
                          capture_output=True).returncode == 0


def run_driver(exe, states, horizon: int, tmp_path, driver, cap: int = 0) -> np.ndarray:
    """Run the batch driver ``exe`` on ``states`` with the leader model ``driver`` (a DriverModel)."""
    rows = np.zeros((len(states), IN_PLAN + horizon))
    for i, s in enumerate(states):
        write_input(rows[i], s, horizon)
        write_driver(rows[i], driver_vector(driver))
    (tmp_path / "in.bin").write_bytes(rows.astype("<f8").tobytes())
    cmd = [str(exe), str(tmp_path / "in.bin"), str(tmp_path / "out.bin")] + ([str(cap)] if cap else [])
    env = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0", "UBSAN_OPTIONS": "print_stacktrace=1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr, proc.stderr[-3000:]
    assert proc.stderr.strip() == f"{len(states)} states"
    out = np.frombuffer((tmp_path / "out.bin").read_bytes(), "<f8")
    return out.reshape(len(states), horizon + INFO_LEN + 1)


@pytest.mark.slow
@pytest.mark.parametrize("nodes", [10, 50, 200, 1000])
def test_sanitized_step_has_no_reports_and_equals_the_library(nodes, tmp_path):
    if shutil.which("gcc") is None or not _sanitizer_available(tmp_path):
        pytest.skip("gcc with libasan/libubsan is needed for the sanitizer build")
    config = SdhlConfig().with_nodes(nodes)
    horizon = config.tree.horizon
    exe = build_driver(config, tmp_path / "san", flags=SAN_FLAGS)
    standstill = [s for s in _kink_sweep(400, seed=11) if s.v == 0.0]
    states = [KINK_STATE, *STATES, *_kink_sweep(300, seed=nodes), *standstill]
    assert len(standstill) >= 50
    ctrl = controller(config)
    out = run_driver(exe, states, horizon, tmp_path, config.driver)
    for row, s in zip(out, states):
        r = ctrl.step(s)
        assert row[horizon + INFO_STATUS] == 0 and r.ok
        assert abs(row[0] - r.u0) <= 1e-9
    # the backup path: every state solved by DAQP under the sanitizers
    forced = run_driver(exe, states[:80], horizon, tmp_path, config.driver, cap=2)
    assert np.all(forced[:, horizon + INFO_STATUS] == 0)
    assert np.all(np.abs(forced[:, 0] - out[:80, 0]) <= 1e-6)
