#!/usr/bin/env bash
# A baseline (ACT or Diffusion Policy) trained like the shipped EndoWAM, for Table 1 at a matched
# budget: the same EndoMotion build (RECIPE_DIR's, built by scripts/train_endowam.sh's commands),
# the same RECIPE_STEPS x RECIPE_BATCH (6000 x 16), one torch thread and one data-loader worker, a
# checkpoint every RECIPE_STEPS/6 steps, and the same learning curve (held-out accuracy of the
# executed action's bins, dev-seed lerobot-eval) as run "<policy>" in results/learning_curve.json.
#   ./scripts/train_baseline.sh act          # or diffusion
# The policy's config is configs/<policy>.json with the benchmark's CPU overrides
# (lerobot_endowam/benchmark/catalog.py). Every stage resumes, as in train_endowam.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
POLICY=${1:-}
case "$POLICY" in act|diffusion) ;; *) echo "usage: $0 act|diffusion" >&2; exit 2 ;; esac
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
W=${RECIPE_DIR:-outputs/recipe}
EPISODES=${RECIPE_EPISODES:-20}
STEPS=${RECIPE_STEPS:-6000}
BATCH=${RECIPE_BATCH:-16}
NOISE=${RECIPE_DETECTOR_NOISE:-off}
for v in EPISODES STEPS BATCH; do
  case "${!v}" in ''|*[!0-9]*) echo "error: RECIPE_$v must be a positive integer, got '${!v}'" >&2; exit 2 ;; esac
done
if [ "$STEPS" -lt 6 ] || [ "$BATCH" -lt 1 ]; then
  echo "error: need RECIPE_STEPS >= 6 (a checkpoint every STEPS/6) and RECIPE_BATCH >= 1" >&2; exit 2
fi
case "$W" in /*) echo "error: RECIPE_DIR must be relative to the checkout" >&2; exit 2 ;; esac
mkdir -p "$W"
RECIPE_TAG=$POLICY
source scripts/recipe_lib.sh

stamp "dataset: $EPISODES trajectories per procedure x 8 rolls, detector noise $NOISE (resumes or reuses the build)"
.venv/bin/endowam-build-dataset --root "$W/endomotion" --repo-id local/endomotion \
  --episodes-per-task "$EPISODES" --seed 0 --num-workers 2 --detector-noise "$NOISE"
.venv/bin/endowam-build-dataset --root "$W/heldout" --repo-id local/heldout \
  --episodes-per-task 2 --seed 5000 --num-workers 2 --detector-noise "$NOISE"

read -r -a overrides <<< "$(.venv/bin/python -c "from lerobot_endowam.benchmark.catalog import BY_NAME; print(' '.join(BY_NAME['$POLICY'].cpu_overrides))")"
train_or_resume "$W/train_$POLICY" "$STEPS" --config_path="configs/$POLICY.json" \
  --dataset.repo_id=local/endomotion --dataset.root="$W/endomotion" \
  --batch_size="$BATCH" --num_workers=1 --save_freq=$((STEPS / 6)) --log_freq=100 \
  --env_eval_freq=0 --policy.device=cpu --job_name="${POLICY}_recipe" "${overrides[@]}"

stamp "learning curve"
OMP_NUM_THREADS=1 .venv/bin/endowam-learning-curve --train-dir "$W/train_$POLICY" --heldout "$W/heldout" \
  --out results/learning_curve --episodes 8 --seed 3000 --work-dir "$W/learning_curve" --label "$POLICY"
stamp "done"
