#!/usr/bin/env bash
# The recipe of the shipped checkpoint (checkpoints/endowam_small), from scratch on a CPU:
#   1. EndoMotion: 20 expert trajectories per procedure x 8 rolls (training seeds from 0), and a
#      held-out build of 2 per procedure from seed 5000 for the offline accuracy, both labelled
#      from the noise-free detector (RECIPE_DETECTOR_NOISE=off; realistic = a live detector's errors),
#      with the rule's depth-read wall stop on advancing (RECIPE_WALL_STOP=on; off labels without it);
#   2. lerobot-train of configs/endowam_small.json, RECIPE_STEPS steps x batch 16, one torch thread
#      and one data-loader worker, a checkpoint every RECIPE_STEPS/6 steps
#      (RECIPE_FAST=on: compiled blocks + bfloat16 autocast, on a CPU with bfloat16 arithmetic);
#   3. endowam-learning-curve over those checkpoints (held-out accuracy, dev-seed lerobot-eval);
#   4. copy the last checkpoint's pretrained_model (no optimizer state) to checkpoints/endowam_small.
# Every stage resumes: the builds continue from their finished parts, training from its last
# checkpoint, the learning curve from its JSON. Work files go to RECIPE_DIR (outputs/recipe).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
SHIP=${RECIPE_SHIP:-checkpoints/endowam_small}
LABEL=${RECIPE_LABEL:-endowam}
source scripts/recipe_lib.sh
recipe_settings  # W EPISODES STEPS BATCH NOISE
FAST=$(fast_args)
require_label RECIPE_LABEL "$LABEL"
mkdir -p "$W"
t0=$(date +%s)
recipe_datasets "$W" "$EPISODES" "$NOISE"

t_data=$(date +%s)
train_or_resume "$W/train" "$STEPS" --config_path=configs/endowam_small.json \
  --dataset.repo_id=local/endomotion --dataset.root="$W/endomotion" \
  --batch_size="$BATCH" --num_workers=1 --save_freq=$((STEPS / 6)) --log_freq=100 \
  --env_eval_freq=0 --policy.device=cpu --job_name=endowam_small_recipe $FAST

t_train=$(date +%s)
stamp "learning curve"
OMP_NUM_THREADS=1 .venv/bin/endowam-learning-curve --train-dir "$W/train" --heldout "$W/heldout" \
  --out results/learning_curve --episodes 8 --seed 3000 --work-dir "$W/learning_curve" --label "$LABEL"

final="$W/train/checkpoints/$(printf %06d "$STEPS")/pretrained_model"
# What the weights came from (read into results/benchmark.json's row by endowam-benchmark).
recipe_card_once "$final" --dataset "$W/endomotion" --heldout "$W/heldout" --steps "$STEPS" --episodes "$EPISODES" \
  --batch-size "$BATCH" --data-seconds $((t_data - t0)) --train-seconds $((t_train - t_data))
ship "$final" "$SHIP" RECIPE_SHIP || exit 0
stamp "done"
