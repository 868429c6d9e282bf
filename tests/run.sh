#!/usr/bin/env bash
# The README's test command: set up .venv (idempotent), build the solvers, run the suite on the host, then the
# full state corpus, then the SocketCAN suite on a real vcan0 (inside a QEMU microVM when this kernel has no CAN).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test]"
.venv/bin/sdhl generate
.venv/bin/python -m pytest -q -m "not vcan" "$@"
# The full state corpus (>= 10^6 closed-loop and kink-sweep states, every one solved, a sample against Clarabel,
# KKT residuals): about 5 minutes on 2 cores.
.venv/bin/python -m pytest -q -m corpus -p no:cacheprovider tests/test_corpus.py
# Only the modules with vcan tests are collected: imports are slow under emulation.
SDHL_VM_TIMEOUT=${SDHL_VM_TIMEOUT:-2400} tests/vcan/run_in_vm.sh .venv/bin/python -m pytest -q -m vcan \
  -p no:cacheprovider -p no:hypothesispytest tests/test_vcan_smoke.py tests/test_sil.py
