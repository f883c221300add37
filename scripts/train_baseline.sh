#!/usr/bin/env bash
# A baseline (ACT or Diffusion Policy) trained beside the shipped EndoWAM, for Table 1: the same
# EndoMotion build and held-out build (scripts/train_endowam.sh's, under RECIPE_DIR), one torch
# thread and one data-loader worker, RECIPE_STEPS x RECIPE_BATCH (default 6000 x 16, the EndoWAM
# recipe's; the README says which budget each row used), a checkpoint every RECIPE_STEPS/6 steps,
# and the same learning curve (held-out accuracy of the executed action's bins, dev-seed
# lerobot-eval), as run "<policy>" in results/learning_curve.json.
#   ./scripts/train_baseline.sh act          # or diffusion
# The policy's config is configs/<policy>.json with the benchmark's CPU overrides
# (lerobot_endowam/benchmark/catalog.py). Every stage resumes, as in train_endowam.sh. The last
# checkpoint gets an endowam_recipe.json (data fingerprints, wall times) that endowam-benchmark
# reads into its results/benchmark.json row.
set -euo pipefail
cd "$(dirname "$0")/.."
POLICY=${1:-}
case "$POLICY" in act|diffusion) ;; *) echo "usage: $0 act|diffusion" >&2; exit 2 ;; esac
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
RECIPE_TAG=$POLICY
source scripts/recipe_lib.sh
recipe_settings  # W EPISODES STEPS BATCH NOISE
mkdir -p "$W"
t0=$(date +%s)
recipe_datasets "$W" "$EPISODES" "$NOISE"

t_data=$(date +%s)
read -r -a overrides <<< "$(.venv/bin/python -c "from lerobot_endowam.benchmark.catalog import BY_NAME; print(' '.join(BY_NAME['$POLICY'].cpu_overrides))")"
train_or_resume "$W/train_$POLICY" "$STEPS" --config_path="configs/$POLICY.json" \
  --dataset.repo_id=local/endomotion --dataset.root="$W/endomotion" \
  --batch_size="$BATCH" --num_workers=1 --save_freq=$((STEPS / 6)) --log_freq=100 \
  --env_eval_freq=0 --policy.device=cpu --job_name="${POLICY}_recipe" "${overrides[@]}"

t_train=$(date +%s)
final="$W/train_$POLICY/checkpoints/$(printf %06d "$STEPS")/pretrained_model"
recipe_card_once "$final" --dataset "$W/endomotion" --heldout "$W/heldout" --steps "$STEPS" --episodes "$EPISODES" \
  --batch-size "$BATCH" --data-seconds $((t_data - t0)) --train-seconds $((t_train - t_data)) \
  --command "RECIPE_DIR=$W RECIPE_STEPS=$STEPS RECIPE_EPISODES=$EPISODES RECIPE_BATCH=$BATCH ./scripts/train_baseline.sh $POLICY"
stamp "learning curve"
OMP_NUM_THREADS=1 .venv/bin/endowam-learning-curve --train-dir "$W/train_$POLICY" --heldout "$W/heldout" \
  --out results/learning_curve --episodes 8 --seed 3000 --work-dir "$W/learning_curve" --label "$POLICY"
stamp "done"
