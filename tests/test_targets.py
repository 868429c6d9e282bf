"""The generated step on embedded targets (issue 15, item 4): the aarch64 build run under ``qemu-aarch64`` equals the
x86-64 build to 1e-9 on a state corpus; the Cortex-M7 static library has no heap symbols, only <math.h> and the
memory functions from libc, a sane size report in its manifest, and a firmware folder that builds with the target
compiler alone. A missing cross compiler or emulator skips, except under CI (``CI=true`` or
``SDHL_REQUIRE_TARGETS=1``: tests/run.sh installs them), where it fails."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from codegen.generate import build_driver
from codegen.targets import (ALLOWED_UNDEFINED, HEAP_SYMBOLS, POSIX_CLOCK, TARGET_NAMES, TARGETS, build_target,
                             check_tools, worst_stack)
from sdhl_runtime.config import SdhlConfig, spec_hash
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.solver import INFO_LEN, INFO_OBJECTIVE, INFO_STATUS, STATUS_NAMES

from _solvers import controller
from test_controller import KINK_STATE, STATES, _kink_sweep
from test_sanitizers import run_driver

REQUIRED = os.environ.get("CI", "").lower() == "true" or os.environ.get("SDHL_REQUIRE_TARGETS") == "1"
ROOT = Path(__file__).resolve().parents[1]


def _need(target: str) -> None:
    try:
        check_tools(TARGETS[target])
    except ConfigError as exc:
        if REQUIRED:
            pytest.fail(f"CI requires the {target} toolchain: {exc}", pytrace=False)
        pytest.skip(str(exc))


def _qemu() -> str:
    exe = shutil.which("qemu-aarch64") or shutil.which("qemu-aarch64-static")
    if exe is None:
        msg = "qemu-aarch64 is not on PATH: apt-get install qemu-user"
        if REQUIRED:
            pytest.fail(f"CI requires it: {msg}", pytrace=False)
        pytest.skip(msg)
    return exe


# -- no toolchain needed ---------------------------------------------------------------------------------------


def test_cli_targets_are_the_codegen_targets():
    from sdhl_runtime.cli.generate import TARGETS as CLI_TARGETS

    assert CLI_TARGETS == TARGET_NAMES


def test_missing_compiler_is_one_line_naming_the_package(tmp_path):
    absent = dataclasses.replace(TARGETS["cortex-m7"], triplet="sdhl-no-such-")
    with pytest.raises(ConfigError, match="install the Debian package gcc-arm-none-eabi"):
        check_tools(absent)
    # the CLI with no cross compiler on PATH: exit 2, one line that says what to install
    env = {**os.environ, "PATH": str(Path(sys.executable).parent)}
    proc = subprocess.run([sys.executable, "-m", "sdhl_runtime.cli", "generate", "--target", "cortex-m7",
                           "--out", str(tmp_path / "t"), "--firmware-dir", str(tmp_path / "fw")],
                          capture_output=True, text=True, env=env, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "arm-none-eabi-gcc" in lines[0] and "apt-get install gcc-arm-none-eabi" in lines[0]


def test_worst_stack_follows_the_deepest_path_and_reports_cycles(tmp_path):
    ci = tmp_path / "a.ci"
    ci.write_text(
        'graph: { title: "a.c"\n'
        'node: { title: "a.c:top" label: "top\\na.c:1:1\\n100 bytes (static)" }\n'
        'node: { title: "a.c:left" label: "left\\na.c:2:1\\n40 bytes (static)" }\n'
        'node: { title: "a.c:right" label: "right\\na.c:3:1\\n10 bytes (static)" }\n'
        'node: { title: "a.c:leaf" label: "leaf\\na.c:4:1\\n50 bytes (static)" }\n'
        'node: { title: "exp" label: "exp\\nmath.h:1:1" shape : ellipse }\n'
        'edge: { sourcename: "a.c:top" targetname: "a.c:left" }\n'
        'edge: { sourcename: "a.c:top" targetname: "a.c:right" }\n'
        'edge: { sourcename: "a.c:right" targetname: "a.c:leaf" }\n'
        'edge: { sourcename: "a.c:left" targetname: "exp" }\n}\n')
    r = worst_stack([ci], "top")
    assert r["worst_path_bytes"] == 160 and r["worst_path"] == ["top", "right", "leaf"]
    assert r["not_counted"] == ["exp"] and not r["recursion"] and r["all_frames_static"]
    assert r["largest_frame"] == {"function": "top", "bytes": 100}
    ci.write_text(ci.read_text().replace("}\n}", "}\nedge: { sourcename: \"a.c:leaf\" targetname: \"a.c:top\" }\n}")
                  .replace("40 bytes (static)", "40 bytes (dynamic,bounded)"))
    r = worst_stack([ci], "top")
    assert r["recursion"] and not r["all_frames_static"]


# -- Cortex-M7 ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def m7(tmp_path_factory):
    _need("cortex-m7")
    root = tmp_path_factory.mktemp("m7")
    built = build_target(SdhlConfig(), "cortex-m7", out=root / "targets", firmware_root=root / "firmware")
    return built, json.loads(built.manifest.read_text())


@pytest.mark.slow
def test_cortex_m7_library_has_no_heap_and_only_math_from_libc(m7):
    built, manifest = m7
    nm = TARGETS["cortex-m7"].tool("nm")
    out = subprocess.run([nm, "-A", str(built.library)], capture_output=True, text=True, check=True).stdout
    undefined = {line.split()[-1] for line in out.splitlines() if line.split()[-2:-1] == ["U"]}
    defined = {line.split()[-1] for line in out.splitlines() if len(line.split()) >= 3 and line.split()[-2] != "U"}
    imported = undefined - defined
    assert imported and not imported & HEAP_SYMBOLS, imported
    assert imported <= ALLOWED_UNDEFINED, imported - ALLOWED_UNDEFINED  # no clock_gettime, no stdio
    assert sorted(imported) == manifest["size"]["undefined_symbols"] and manifest["size"]["heap_symbols"] == []
    # the whole example firmware, linked with newlib: still no allocator pulled in
    elf = built.directory / "example.elf"
    syms = subprocess.run([nm, str(elf)], capture_output=True, text=True, check=True).stdout.split()
    assert not set(syms) & HEAP_SYMBOLS


@pytest.mark.slow
def test_cortex_m7_size_report_is_in_the_manifest_and_sane(m7):
    built, manifest = m7
    assert manifest["target"] == "cortex-m7" and manifest["spec_hash"] == spec_hash(SdhlConfig())
    size = manifest["size"]
    lib = size["library"]
    assert 4_000 < lib["text"] < 200_000 and 0 < lib["rodata"] < 20_000
    assert lib["data"] == 0 and lib["bss"] == 0  # the step keeps everything in the caller's workspace
    stack = size["stack"]
    assert stack["all_frames_static"] and not stack["recursion"]
    assert stack["worst_path"][0] == "sdhl_n50_step"
    assert 0 < stack["largest_frame"]["bytes"] <= stack["worst_path_bytes"] < 8_192
    ws = {int(n): b for n, b in size["workspace_bytes"].items()}
    assert sorted(ws) == [10, 50, 100] and ws[10] < ws[50] < ws[100] < 200_000
    assert ws[50] == size["workspace_bytes_this_build"]
    # the linked example holds the workspace in .bss, statically
    assert size["linked_example"]["bss"] >= ws[50]
    header = (built.firmware / "sdhl_n50.h").read_text()
    assert f"#define SDHL_N50_WORKSPACE_BYTES {ws[50]} " in header


@pytest.mark.slow
def test_firmware_folder_builds_with_the_target_compiler_alone(m7, tmp_path):
    built, _ = m7
    folder = tmp_path / "fw"
    shutil.copytree(built.firmware, folder)
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        ["Makefile", "README.txt", "main.c", "sdhl_n50.h", "sdhl_n50_abi.h", "sdhl_n50_adapt.c",
         "sdhl_n50_condense.c", "sdhl_n50_condense.h", "sdhl_n50_model.c", "sdhl_n50_model.h", "sdhl_n50_qp.c",
         "sdhl_n50_solver.h", "sdhl_n50_step.c", "sdhl_n50_tree.c"])
    main = (folder / "main.c").read_text()
    assert len(main.splitlines()) <= 25 and "malloc" not in main and "static double workspace" in main
    if shutil.which("make") is None:
        pytest.skip("make is not on PATH")
    # no Python, no repository: the compiler and binutils of the target only
    env = {"PATH": str(Path(shutil.which(TARGETS["cortex-m7"].cc)).parent), "HOME": str(tmp_path)}
    proc = subprocess.run([shutil.which("make"), "-C", str(folder)], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (folder / "example.elf").stat().st_size > 0 and (folder / "libsdhl_n50.a").exists()


# -- aarch64 -----------------------------------------------------------------------------------------------------


def _corpus() -> list:
    standstill = [s for s in _kink_sweep(600, seed=7) if s.v == 0.0]
    return [KINK_STATE, *STATES, *_kink_sweep(2500, seed=15), *standstill]


@pytest.mark.slow
@pytest.mark.parametrize("nodes", [10, 50])
def test_aarch64_under_qemu_equals_the_x86_64_build(nodes, tmp_path):
    _need("aarch64")
    qemu = _qemu()
    config = SdhlConfig().with_nodes(nodes)
    horizon = config.tree.horizon
    built = build_target(config, "aarch64", out=tmp_path / "targets", firmware_root=tmp_path / "firmware")
    states = _corpus()
    assert len(states) > 2500 and {1, 2} <= {s.follower_index for s in states}
    native = build_driver(config, tmp_path / "x86", flags=("-O3",), backup=False)
    host = run_driver(native, states, horizon, tmp_path, config.driver)
    wrapper = tmp_path / "qemu_driver.sh"
    wrapper.write_text(f'#!/bin/sh\nexec "{qemu}" "{built.driver}" "$@"\n')
    wrapper.chmod(0o755)
    arm = run_driver(wrapper, states, horizon, tmp_path, config.driver)
    assert arm.shape == host.shape == (len(states), horizon + INFO_LEN + 1)
    status = horizon + INFO_STATUS
    np.testing.assert_array_equal(arm[:, status], host[:, status])
    np.testing.assert_array_equal(arm[:, -1], host[:, -1])  # return codes
    assert np.mean(host[:, status] == 0) > 0.99
    du = np.max(np.abs(arm[:, :horizon] - host[:, :horizon]))
    dobj = np.max(np.abs(arm[:, horizon + INFO_OBJECTIVE] - host[:, horizon + INFO_OBJECTIVE])
                  / np.maximum(1.0, np.abs(host[:, horizon + INFO_OBJECTIVE])))
    identical = int(np.sum(np.all(arm[:, :horizon + 2] == host[:, :horizon + 2], axis=1)))
    print(f"aarch64 vs x86-64, {nodes} nodes, {len(states)} states: max |dU| {du:.3g}, max rel dobjective "
          f"{dobj:.3g}, bit-identical U and objective in {identical}")
    assert du <= 1e-9 and dobj <= 1e-9
    # and against the runtime's x86-64 library (with its backup) where that library's IPM solved the state
    ctrl = controller(config)
    compared = 0
    for row, s in zip(arm[:400], states[:400]):
        r = ctrl.step(s)
        if r.solver != "ipm" or not r.ok:  # the library's backup answered: not in the cross build
            continue
        compared += 1
        assert STATUS_NAMES[int(row[status])] == "ok"
        assert np.max(np.abs(row[:horizon] - np.asarray(r.U))) <= 1e-9
        assert abs(row[horizon + INFO_OBJECTIVE] - r.objective) <= 1e-9 * max(1.0, abs(r.objective))
    assert compared >= 390
    # the firmware folder's example runs on the target: one step, ok, inside the bounds
    run = subprocess.run([qemu, str(built.directory / "example.elf")], capture_output=True)
    assert run.returncode == 0, run


@pytest.mark.slow
def test_aarch64_library_imports_only_math_memory_and_the_clock(tmp_path):
    _need("aarch64")
    built = build_target(SdhlConfig().with_nodes(10), "aarch64", out=tmp_path / "t", firmware_root=tmp_path / "f")
    imported = set(json.loads(built.manifest.read_text())["size"]["undefined_symbols"])
    assert imported <= ALLOWED_UNDEFINED | POSIX_CLOCK and not imported & HEAP_SYMBOLS
    again = build_target(SdhlConfig().with_nodes(10), "aarch64", out=tmp_path / "t", firmware_root=tmp_path / "f")
    assert again.reused and again.manifest == built.manifest
