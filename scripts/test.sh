#!/usr/bin/env bash
# The test suite: set-up (idempotent, from a bare machine), ruff, then pytest on CPU, offline.
#   ./scripts/test.sh          the suite CI runs (every test but the long end-to-end runs)
#   ./scripts/test.sh --all    the same plus the end-to-end runs of LeRobot's and our commands
#                              (pytest -m slow: lerobot-train/eval/--resume, accelerate, endowam-benchmark, ...)
# Any other arguments go to pytest (e.g. -k NAME, --durations=30; a -m of your own replaces "not slow").
set -euo pipefail
cd "$(dirname "$0")/.."
select=(-m "not slow")
args=()
for a in "$@"; do
  if [ "$a" = --all ]; then select=(); else args+=("$a"); fi
done
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
# Two workers, one file each at a time (module fixtures are built once), one torch thread per
# process: on 2 cores, contended torch threads are several times slower than one.
export OMP_NUM_THREADS=1
# Lint and format first (pyproject's [tool.ruff], LeRobot's settings): a failing check stops before the tests.
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest tests -q -p no:cacheprovider --timeout=900 -n 2 --dist loadfile "${select[@]}" "${args[@]}"
