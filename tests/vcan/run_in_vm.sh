#!/usr/bin/env bash
# Run a command where SocketCAN vcan0 exists (the host, or a QEMU microVM); see tests/vcan/README.md.
# Usage: tests/vcan/run_in_vm.sh [--] COMMAND ARGS...
set -euo pipefail
here=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd)
# vm.py needs only the standard library: any Python 3.8+ will do, the checkout's venv if it exists.
for py in "$here/../../.venv/bin/python" python3 /usr/bin/python3; do
  if command -v "$py" >/dev/null 2>&1; then exec "$py" "$here/vm.py" "$@"; fi
done
echo "run_in_vm: error: no python3 found (apt-get install -y python3)" >&2
exit 125
