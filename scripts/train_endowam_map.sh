#!/usr/bin/env bash
# The recipe of checkpoints/endowam_small_map_dagger3 (EndoWAM reading its region map, three DAgger
# iterations), from scratch on a CPU, one command:
#   1. the BC recipe's datasets (scripts/train_endowam.sh's two builds under RECIPE_DIR);
#   2. lerobot-train of configs/endowam_small.json with the region map on H read by the action
#      expert (lambda_region_map 1, state_in_world_model, map_conditioning), RECIPE_STEPS (6000) x
#      RECIPE_BATCH (16), a checkpoint every RECIPE_STEPS/6; compiled blocks + bfloat16 autocast
#      (RECIPE_FAST, default on here as the shipped run; off on a CPU without bfloat16 arithmetic);
#   3. MAP_TEACHER_STEPS (2000) more with the annotated region in the map's place on half of the
#      samples (map_teacher_forcing 0.5), a checkpoint every MAP_TEACHER_STEPS/4;
#   4. three DAgger iterations (scripts/dagger_endowam.sh), each driven by the previous stage's last
#      checkpoint and merged after its aggregate: rollout seeds 100 / 200 / 300, the expert's command
#      at rate 0.5 / 0.5 / 0.25, MAP_DAGGER_STEPS ("2400 2400 4800") steps, lerobot-train seeds
#      2001 / 2002 / 2003;
#   5. the third iteration's checkpoint with the most dev-seed successes (DAGGER_PICK=dev_best) to
#      MAP_SHIP (default RECIPE_DIR/ship_map_dagger3; nothing is overwritten).
# Every stage draws its learning curve (MAP_CURVE_OUT, results/learning_curve, labels MAP_LABEL_cond, _teacher,
# _dagger1, _dagger2, _dagger3; MAP_DEV_EPISODES, 8, dev seeds per procedure from 3000) and resumes:
# rerun the same command after an interruption (a training stopped before its first checkpoint
# leaves a folder it cannot resume from: move that one away, nothing is deleted). MAP_DAGGER_EPISODES (20) rollouts per procedure
# and iteration.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
export RECIPE_FAST=${RECIPE_FAST:-on}
RECIPE_TAG=map
source scripts/recipe_lib.sh
recipe_settings  # W EPISODES STEPS BATCH NOISE, each checked
FAST=$(fast_args)
TEACHER_STEPS=${MAP_TEACHER_STEPS:-2000}
read -r -a DAGGER_STEPS <<< "${MAP_DAGGER_STEPS:-2400 2400 4800}"
LABEL=${MAP_LABEL:-endowam_map_recipe}
DEV=${MAP_DEV_EPISODES:-8}
ROLLOUTS=${MAP_DAGGER_EPISODES:-20}
CURVE=${MAP_CURVE_OUT:-results/learning_curve}
SHIP=${MAP_SHIP:-$W/ship_map_dagger3}
require_whole MAP_TEACHER_STEPS "$TEACHER_STEPS"
require_whole MAP_DEV_EPISODES "$DEV"
require_whole MAP_DAGGER_EPISODES "$ROLLOUTS"
if [ "$DEV" -lt 1 ] || [ "$ROLLOUTS" -lt 1 ] || [ "$ROLLOUTS" -gt 100 ]; then
  echo "error: MAP_DEV_EPISODES must be >= 1 and MAP_DAGGER_EPISODES in 1..100 (the iterations' rollout seeds start" \
       "100 apart), got $DEV and $ROLLOUTS" >&2; exit 2
fi
if [ "$BATCH" -ne 16 ]; then
  echo "error: RECIPE_BATCH must be 16 here (scripts/dagger_endowam.sh fine-tunes at batch 16), got $BATCH" >&2; exit 2
fi
if [ "${#DAGGER_STEPS[@]}" -ne 3 ]; then
  echo "error: MAP_DAGGER_STEPS must be three step counts (one per DAgger iteration), got '${MAP_DAGGER_STEPS:-}'" >&2
  exit 2
fi
for s in "${DAGGER_STEPS[@]}"; do
  require_whole MAP_DAGGER_STEPS "$s"
  if [ "$s" -lt 4 ]; then echo "error: each of MAP_DAGGER_STEPS must be >= 4 (a checkpoint every steps/4), got $s" >&2; exit 2; fi
done
if [ "$TEACHER_STEPS" -lt 4 ]; then echo "error: MAP_TEACHER_STEPS must be >= 4, got $TEACHER_STEPS" >&2; exit 2; fi
require_label MAP_LABEL "$LABEL"
require_curve_out MAP_CURVE_OUT "$CURVE"
for d in "$SHIP" "$CURVE"; do
  case "$d" in /*) echo "error: MAP_SHIP and MAP_CURVE_OUT must be relative to the checkout" >&2; exit 2 ;; esac
done
mkdir -p "$W"

recipe_datasets "$W" "$EPISODES" "$NOISE"
curve() {  # curve TRAIN_DIR LABEL STEP_OFFSET
  stamp "learning curve $2"
  OMP_NUM_THREADS=1 .venv/bin/endowam-learning-curve --train-dir "$1" --heldout "$W/heldout" \
    --out "$CURVE" --episodes "$DEV" --seed 3000 --work-dir "$W/learning_curve" --label "$2" --step-offset "$3"
}
last() { echo "$1/checkpoints/$(printf %06d "$2")/pretrained_model"; }

stamp "the map read by the action expert: $STEPS steps"
train_or_resume "$W/train_map_cond" "$STEPS" --config_path=configs/endowam_small.json \
  --dataset.repo_id=local/endomotion --dataset.root="$W/endomotion" \
  --batch_size="$BATCH" --num_workers=1 --save_freq=$((STEPS / 6)) --log_freq=100 --env_eval_freq=0 \
  --policy.device=cpu --policy.push_to_hub=false --policy.lambda_region_map=1.0 --policy.state_in_world_model=true \
  --policy.map_conditioning=true --job_name=endowam_map_cond $FAST
curve "$W/train_map_cond" "${LABEL}_cond" 0

stamp "teacher forcing the map: $TEACHER_STEPS steps"
train_or_resume "$W/train_map_teacher" "$TEACHER_STEPS" --policy.path="$(last "$W/train_map_cond" "$STEPS")" \
  --dataset.repo_id=local/endomotion --dataset.root="$W/endomotion" \
  --batch_size="$BATCH" --num_workers=1 --save_freq=$((TEACHER_STEPS / 4)) --log_freq=100 --env_eval_freq=0 \
  --policy.device=cpu --policy.push_to_hub=false --policy.map_teacher_forcing=0.5 \
  --seed=2001 --job_name=endowam_map_teacher
curve "$W/train_map_teacher" "${LABEL}_teacher" "$STEPS"

driver=$(last "$W/train_map_teacher" "$TEACHER_STEPS") base="$W/endomotion" done_steps=$((STEPS + TEACHER_STEPS))
betas=(0.5 0.5 0.25)
for i in 1 2 3; do
  n=${DAGGER_STEPS[$((i - 1))]} dir="$W/dagger$i"
  pick=last ship="$dir/ship"
  if [ "$i" -eq 3 ]; then pick=dev_best ship=$SHIP; fi
  stamp "DAgger iteration $i of 3"
  RECIPE_DIR=$W DAGGER_DIR=$dir DAGGER_DRIVER=$driver DAGGER_BASE=$base DAGGER_BC_STEPS=$done_steps \
    DAGGER_STEPS=$n DAGGER_EPISODES=$ROLLOUTS DAGGER_DEV_EPISODES=$DEV DAGGER_CURVE_OUT=$CURVE DAGGER_BETA=${betas[$((i - 1))]} DAGGER_SEED=$((100 * i)) \
    DAGGER_TRAIN_SEED=$((2000 + i)) DAGGER_LABEL="${LABEL}_dagger$i" DAGGER_TASKS="ureteroscopy esophagoscopy ercp" DAGGER_PICK=$pick DAGGER_SHIP=$ship \
    ./scripts/dagger_endowam.sh
  driver=$(last "$dir/train" "$n") base="$dir/aggregate" done_steps=$((done_steps + n))
done
stamp "done: $SHIP"
