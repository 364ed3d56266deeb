#!/usr/bin/env bash
# All tests on a fresh machine: install (Python deps into .venv; as root also the Debian
# packages of the vcan0 VM test), then pytest. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
# the processes the tests start find the project's executables (cantools, vng, virtme-run, hil...)
# in the venv first, as on a fresh machine where nothing else has them
export PATH="$PWD/.venv/bin:$PATH"
if [ -f tools/install_system_deps.sh ]; then bash tools/install_system_deps.sh; fi
export OPENBLAS_NUM_THREADS=1
# lint first: the rules are in pyproject.toml [tool.ruff]; a finding fails the run like a test
.venv/bin/ruff check . || { echo "test.sh: ruff check found problems (see above); fix them or run: .venv/bin/ruff check --fix ."; exit 1; }
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "test.sh: pytest collected no tests"; fi
exit "$rc"
