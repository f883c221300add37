#!/usr/bin/env bash
# The main job at demo size, on a CPU: set up, then `endowam-benchmark --profile demo` for EndoWAM
# and the classical servo: build a small EndoMotion (3 procedures x 4 expert trajectories x 8
# rolls), train the small EndoWAM preset for 300 steps with lerobot-train, evaluate it and
# lumen_servo with lerobot-eval under the viewpoint protocol (8 episodes per procedure, seeds
# 1000-1007) next to the privileged expert, measure parameters and control rate, and print
# Table 1. Work files land in outputs/demo, the tables in outputs/demo/results. Rerunning resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
.venv/bin/endowam-benchmark --profile demo --policies lumen_servo endowam --no-zero-shot \
  --steps "${DEMO_STEPS:-300}" --trials "${DEMO_EVAL_EPISODES:-8}" \
  --work-dir outputs/demo --output-dir outputs/demo/results "$@"
