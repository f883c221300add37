#!/usr/bin/env bash
# The recipe of the shipped checkpoint (checkpoints/endowam_small), from scratch on a CPU:
#   1. EndoMotion: 20 expert trajectories per procedure x 8 rolls (training seeds from 0), and a
#      held-out build of 2 per procedure from seed 5000 for the offline accuracy, both labelled
#      from the noise-free detector (RECIPE_DETECTOR_NOISE=off; realistic = a live detector's errors);
#   2. lerobot-train of configs/endowam_small.json, RECIPE_STEPS steps x batch 16, one torch thread
#      and one data-loader worker, a checkpoint every RECIPE_STEPS/6 steps;
#   3. endowam-learning-curve over those checkpoints (held-out accuracy, dev-seed lerobot-eval);
#   4. copy the last checkpoint's pretrained_model (no optimizer state) to checkpoints/endowam_small.
# Every stage resumes: the builds continue from their finished parts, training from its last
# checkpoint, the learning curve from its JSON. Work files go to RECIPE_DIR (outputs/recipe).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
W=${RECIPE_DIR:-outputs/recipe}
EPISODES=${RECIPE_EPISODES:-20}
STEPS=${RECIPE_STEPS:-6000}
BATCH=${RECIPE_BATCH:-16}
SHIP=${RECIPE_SHIP:-checkpoints/endowam_small}
NOISE=${RECIPE_DETECTOR_NOISE:-off}
LABEL=${RECIPE_LABEL:-endowam}
for v in EPISODES STEPS BATCH; do
  case "${!v}" in ''|*[!0-9]*) echo "error: RECIPE_$v must be a positive integer, got '${!v}'" >&2; exit 2 ;; esac
done
if [ "$STEPS" -lt 6 ] || [ "$BATCH" -lt 1 ] || [ "$EPISODES" -lt 1 ]; then
  echo "error: need RECIPE_STEPS >= 6 (a checkpoint every STEPS/6), RECIPE_BATCH >= 1, RECIPE_EPISODES >= 1" >&2
  exit 2
fi
case "$NOISE" in realistic|off) ;; *) echo "error: RECIPE_DETECTOR_NOISE must be realistic or off, got '$NOISE'" >&2; exit 2 ;; esac
case "$LABEL" in ''|*[!A-Za-z0-9_]*) echo "error: RECIPE_LABEL must be letters, digits or _, got '$LABEL'" >&2; exit 2 ;; esac
case "$W" in /*) echo "error: RECIPE_DIR must be relative to the checkout (it is written into the shipped train config)" >&2; exit 2 ;; esac
mkdir -p "$W"
source scripts/recipe_lib.sh
t0=$(date +%s)

stamp "dataset: $EPISODES trajectories per procedure x 8 rolls, detector noise $NOISE"
.venv/bin/endowam-build-dataset --root "$W/endomotion" --repo-id local/endomotion \
  --episodes-per-task "$EPISODES" --seed 0 --num-workers 2 --detector-noise "$NOISE"
stamp "held-out dataset: 2 trajectories per procedure from seed 5000"
.venv/bin/endowam-build-dataset --root "$W/heldout" --repo-id local/heldout \
  --episodes-per-task 2 --seed 5000 --num-workers 2 --detector-noise "$NOISE"

t_data=$(date +%s)
train_or_resume "$W/train" "$STEPS" --config_path=configs/endowam_small.json \
  --dataset.repo_id=local/endomotion --dataset.root="$W/endomotion" \
  --batch_size="$BATCH" --num_workers=1 --save_freq=$((STEPS / 6)) --log_freq=100 \
  --env_eval_freq=0 --policy.device=cpu --job_name=endowam_small_recipe

t_train=$(date +%s)
stamp "learning curve"
OMP_NUM_THREADS=1 .venv/bin/endowam-learning-curve --train-dir "$W/train" --heldout "$W/heldout" \
  --out results/learning_curve --episodes 8 --seed 3000 --work-dir "$W/learning_curve" --label "$LABEL"

final="$W/train/checkpoints/$(printf %06d "$STEPS")/pretrained_model"
ship "$final" "$SHIP" RECIPE_SHIP || exit 0
# What the shipped weights came from (read into results/benchmark.json's row by endowam-benchmark).
.venv/bin/python -m lerobot_endowam.benchmark.recipe_card --out "$SHIP/endowam_recipe.json" \
  --dataset "$W/endomotion" --heldout "$W/heldout" --steps "$STEPS" --episodes "$EPISODES" --batch-size "$BATCH" \
  --data-seconds $((t_data - t0)) --train-seconds $((t_train - t_data))
stamp "done"
