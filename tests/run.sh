#!/usr/bin/env bash
# The README's test command: set up .venv (idempotent), build the solvers, run the suite on the host, then the
# full state corpus, then the SocketCAN suite on a real vcan0 (inside a QEMU microVM when this kernel has no CAN).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test]"
# Cross toolchains and the user-mode emulator for tests/test_targets.py (aarch64 under qemu, Cortex-M7); installed
# here, so those tests must not skip.
if ! command -v aarch64-linux-gnu-gcc >/dev/null || ! command -v arm-none-eabi-gcc >/dev/null \
    || ! command -v qemu-aarch64 >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc-aarch64-linux-gnu \
    libc6-dev-arm64-cross qemu-user gcc-arm-none-eabi binutils-arm-none-eabi libnewlib-arm-none-eabi >/dev/null
fi
export SDHL_REQUIRE_TARGETS=1
# The layer contracts of pyproject.toml ([tool.importlinter]; tests/test_layers.py runs them too).
.venv/bin/lint-imports
.venv/bin/sdhl generate
.venv/bin/python -m pytest -q -m "not vcan" "$@"
# The full state corpus (>= 10^6 closed-loop and kink-sweep states, every one solved, a sample against Clarabel,
# KKT residuals): about 5 minutes on 2 cores.
.venv/bin/python -m pytest -q -m corpus -p no:cacheprovider tests/test_corpus.py
# Only the modules with vcan tests are collected: imports are slow under emulation.
SDHL_VM_TIMEOUT=${SDHL_VM_TIMEOUT:-2400} tests/vcan/run_in_vm.sh .venv/bin/python -m pytest -q -m vcan \
  -p no:cacheprovider -p no:hypothesispytest tests/test_vcan_smoke.py tests/test_sil.py tests/test_vcan_multiprocess.py
