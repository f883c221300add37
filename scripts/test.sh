#!/usr/bin/env bash
# The test suite: set-up (idempotent, from a bare machine), ruff, then pytest on CPU, offline.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
# Two workers, one file each at a time (module fixtures are built once), one torch thread per
# process: on 2 cores, contended torch threads are several times slower than one.
export OMP_NUM_THREADS=1
# Lint first (pyproject's [tool.ruff], LeRobot's settings): a failing check stops before the tests.
.venv/bin/ruff check .
exec .venv/bin/python -m pytest tests -q -p no:cacheprovider --timeout=900 -n 2 --dist loadfile "$@"
