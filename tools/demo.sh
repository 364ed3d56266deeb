#!/usr/bin/env bash
# The main job on a fresh machine: install, build the solver if missing, run plant + ECU +
# recorder on vcan0 (or the loopback bus where there is no SocketCAN), analyse the trace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
export PATH="$PWD/.venv/bin:$PATH"   # the venv's executables first, as on a fresh machine
exec .venv/bin/hil demo "$@"
