"""One ``sdhl plant`` and two ``sdhl node`` processes on a real vcan0 for 30 s of real time (issue 15, item 3).

Each process opens its own socketcan socket on vcan0, as on a car (python-can's virtual bus does not cross
processes), so this runs inside the QEMU microVM where the kernel has no CAN (tests/vcan/run_in_vm.sh). The pass
criteria are physical: the run completes, every follower is commanded every period (within a small tolerance:
software emulation is some 30x slower than the host), the files are written, and follower 2's node, killed
mid-run (SIGKILL) and restarted, is handled: its actuator stops the car while no command arrives, and the
restarted node takes over again (STOP, then SDHL). The latencies are not asserted: they go to
``build/bench/multiprocess_latency.json`` and are printed (docs/deployment.md quotes them).

``SDHL_BENCH_RT_PRIORITY=N`` runs the plant and the nodes with ``--rt-priority N`` (a benchmark run; the default is
normal priority).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _solvers import ensure

from sdhl_runtime.config import SdhlConfig

ROOT = Path(__file__).resolve().parents[1]
DURATION = 30.0
KILL_AT = 6.0  # s of plant time: follower 2's node is killed there and restarted at once
# Share of periods a live controller may miss. Under QEMU's software emulation (about 30x slower than the host) three
# Python processes share two emulated CPUs: 1-4 % were missed at a host load of 2-5, 35 % once at load 7 (other
# test runs on the same 2 cores). CI runs alone; 20 % still fails a node that stops stepping, which is what is
# checked. On real hardware the figure is about 1 % (docs/deployment.md).
TOLERANCE = 0.20


def _start(args: list[str], out: Path) -> subprocess.Popen[bytes]:
    with out.open("wb") as fh:  # the child keeps its own descriptor
        return subprocess.Popen([sys.executable, "-m", "sdhl_runtime.cli", *args], cwd=ROOT, stdout=fh,
                                stderr=subprocess.STDOUT)


def _plant_time(csv: Path, n_vehicles: int) -> float:
    """Plant time reached, from the rows of trajectories.csv (flushed every period)."""
    try:
        with csv.open() as fh:
            rows = sum(1 for _ in fh) - 1
    except FileNotFoundError:
        return -1.0
    return max(rows // n_vehicles - 1, -1) * 0.1


@pytest.mark.vcan
def test_plant_and_two_nodes_on_vcan(vcan_channel: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    build_dir = ensure(SdhlConfig())
    rt = os.environ.get("SDHL_BENCH_RT_PRIORITY")
    plant_out = tmp_path / "plant"
    plant = _start(["plant", "--channel", vcan_channel, "--followers", "2", "--grid", "2:-4:3",
                    "--duration", str(DURATION), "--wait-nodes", "600", "--out", str(plant_out), "--json",
                    *(["--rt-priority", rt] if rt else [])], tmp_path / "plant.out")

    def node(k: int, tag: str) -> subprocess.Popen[bytes]:
        args = ["node", "--channel", vcan_channel, "--follower", str(k), "--build-dir", str(build_dir),
                "--stats", str(tmp_path / f"node{tag}.json")]
        if k == 1:  # one candump log is enough here: writing it costs under emulation
            args += ["--log", str(tmp_path / f"node{tag}.log")]
        if rt:
            args += ["--rt-priority", rt]
        return _start(args, tmp_path / f"node{tag}.out")

    nodes = {"1": node(1, "1"), "2": node(2, "2")}
    csv = plant_out / "trajectories.csv"
    restarted_at: float | None = None
    try:
        deadline = time.monotonic() + 900
        while _plant_time(csv, 4) < KILL_AT:
            assert plant.poll() is None, (tmp_path / "plant.out").read_text()[-2000:]
            assert time.monotonic() < deadline, "the plant never reached the kill time"
            time.sleep(0.5)  # each look reads the file: not too often, the VM is slow enough
        nodes["2"].send_signal(signal.SIGKILL)
        nodes["2"].wait(timeout=60)
        restarted_at = _plant_time(csv, 4)
        nodes["2b"] = node(2, "2b")
        plant.wait(timeout=900)
    finally:
        for p in nodes.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = {tag: p.wait(timeout=120) for tag, p in nodes.items()}
        if plant.poll() is None:
            plant.kill()
    # what the run left, kept for inspection (build/ is git-ignored) whatever the verdict below
    keep = ROOT / "build" / "bench" / "multiprocess_run"
    keep.mkdir(parents=True, exist_ok=True)
    for f in [*tmp_path.glob("node*.json"), *tmp_path.glob("*.out"), plant_out / "metrics.json"]:
        if f.exists():
            shutil.copy(f, keep / f.name)
    assert plant.returncode == 0, (tmp_path / "plant.out").read_text()[-2000:]

    m = json.loads((plant_out / "metrics.json").read_text())
    steps = round(DURATION / 0.1)
    assert m["partial"] is False and m["steps"] == steps
    for name in ("trajectories.csv", "metrics.json", "can.log"):
        assert (plant_out / name).stat().st_size > 0
    assert m["collisions"] == [0, 0] and m["commands_out_of_bounds"] == 0
    f1, f2 = m["followers"]
    # follower 1's node ran throughout: commanded every period
    assert f1["missing"] <= TOLERANCE * steps, f1["missing_at"]
    # follower 2: its actuator stopped the car while its node was dead, and the restarted node took over
    assert f2["actuator_timeouts"] >= 1
    changes = [(c["t"], c["to"]) for c in m["mode_changes"] if c["follower"] == 2]
    stop_t = next(t for t, to in changes if to == "STOP" and t >= KILL_AT - 0.5)
    back_t = next(t for t, to in changes if to == "SDHL" and t > stop_t)
    assert back_t < DURATION - 1.0
    after = [t for t in f2["missing_at"] if t > back_t]
    assert len(after) <= TOLERANCE * steps, after  # commanded every period again once back
    s2b = json.loads((tmp_path / "node2b.json").read_text())
    assert [c["to"] for c in s2b["mode_changes"]][:1] == ["STOP"]  # it starts without data, then recovers
    assert any(c["to"] == "SDHL" for c in s2b["mode_changes"])
    assert codes["1"] == 0 and codes["2b"] == 0, codes  # a clean stop on SIGTERM
    assert codes["2"] == -signal.SIGKILL
    s1 = json.loads((tmp_path / "node1.json").read_text())
    assert s1["frames_logged"] > 0 and (tmp_path / "node1.log").stat().st_size > 0

    bench = {
        "rt_priority": int(rt) if rt else None,
        "sched_fifo": {"plant": m["scheduling"]["sched_fifo"], "nodes": [s1["realtime"]["sched_fifo"],
                                                                         s2b["realtime"]["sched_fifo"]]},
        "in_vm": os.environ.get("SDHL_IN_VM") == "1",
        "duration_s": DURATION, "killed_at_s": KILL_AT, "restarted_at_s": restarted_at, "recovered_at_s": back_t,
        "command_latency_ms": m["command_latency_ms"],
        "followers": [{k: f[k] for k in ("follower", "latency_ms", "histogram", "missing", "late",
                                         "commanded_periods")} for f in (f1, f2)],
        "node_trigger_to_send_us": [s1["trigger_to_send"], s2b["trigger_to_send"]],
        "node_compute_us": [s1["compute"], s2b["compute"]],
        "node_deadline_misses": [s1["deadline_misses"], s2b["deadline_misses"]],
        "plant_broadcast_lag_ms": m["plant_broadcast_lag_ms"],
    }
    out = ROOT / "build" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    name = "multiprocess_latency" + (f"_rt{rt}" if rt else "") + ".json"
    (out / name).write_text(json.dumps(bench, indent=1) + "\n")
    with capsys.disabled():
        print(f"\nmulti-process run on {vcan_channel}: {json.dumps(bench)}")
