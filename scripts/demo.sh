#!/usr/bin/env bash
# The main job on a CPU: set up, then evaluate the best shipped EndoWAM checkpoint
# (checkpoints/endowam_small_map_dagger3, made by scripts/train_endowam_map.sh) with lerobot-eval
# under the viewpoint protocol (32 episodes per procedure, seeds 1000-1031), next to the classical
# lumen_servo and the privileged expert, measure parameters and control rate, and print Table 1.
# Work files land in outputs/demo, the tables and one rollout video per procedure and policy in
# outputs/demo/results. Rerunning resumes. DEMO_EVAL_EPISODES changes the episodes per procedure.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
.venv/bin/endowam-benchmark --profile demo --policies lumen_servo endowam_map_dagger3 --no-zero-shot \
  --checkpoint endowam_map_dagger3=checkpoints/endowam_small_map_dagger3 --trials "${DEMO_EVAL_EPISODES:-32}" \
  --work-dir outputs/demo --output-dir outputs/demo/results "$@"
