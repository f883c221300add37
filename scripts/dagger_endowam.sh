#!/usr/bin/env bash
# One DAgger iteration on top of the behaviour-cloning recipe (scripts/train_endowam.sh), on a CPU:
#   1. the BC recipe's datasets (the same commands: a finished build is found and left alone);
#   2. on-policy data: DAGGER_EPISODES rollouts per procedure of DAGGER_TASKS (default all three; one
#      alone adds data where the policy fails) (training seeds from DAGGER_SEED, default 100) driven by
#      DAGGER_DRIVER (default: the shipped BC checkpoint, trained on RECIPE_TARGET_DISTANCE=depth
#      labels: give the same here, or the aggregate's labels are another rule's), the expert's command executed instead at
#      rate DAGGER_BETA, labelled by the annotator + rule (the BC data's RECIPE_DETECTOR_NOISE), 8 rolls,
#      merged after DAGGER_BASE (default the BC dataset; a later iteration gives the previous aggregate,
#      new DAGGER_SEED and DAGGER_TRAIN_SEED, and the previous iteration's last checkpoint as DAGGER_DRIVER);
#   3. lerobot-train fine-tunes the driver on the aggregate, DAGGER_STEPS x batch 16, one torch
#      thread and one data-loader worker, a checkpoint every DAGGER_STEPS/4 steps;
#   4. endowam-learning-curve (label DAGGER_LABEL, endowam_dagger, drawn after the BC run's steps;
#      DAGGER_DEV_EPISODES, 8, dev seeds per procedure from 3000; into DAGGER_CURVE_OUT, results/learning_curve);
#   5. the last checkpoint's pretrained_model (no optimizer state) to DAGGER_SHIP; with
#      DAGGER_PICK=dev_best the checkpoint of the run that succeeds most on the curve's dev seeds.
# A driver saved under bfloat16 autocast runs and is fine-tuned in float32 on a CPU that emulates
# bfloat16 (DAGGER_BFLOAT16=1 keeps it). Every stage resumes. Work files go to DAGGER_DIR
# (outputs/dagger), the BC data to RECIPE_DIR.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 WANDB_MODE=disabled
R=${RECIPE_DIR:-outputs/recipe}
W=${DAGGER_DIR:-outputs/dagger}
DRIVER=${DAGGER_DRIVER:-checkpoints/endowam_small}
EPISODES=${DAGGER_EPISODES:-20}
STEPS=${DAGGER_STEPS:-2400}
BETA=${DAGGER_BETA:-0.5}
BC_STEPS=${DAGGER_BC_STEPS:-6000}
SHIP=${DAGGER_SHIP:-checkpoints/endowam_small_dagger}
NOISE=${RECIPE_DETECTOR_NOISE:-off}
LABEL=${DAGGER_LABEL:-endowam_dagger}
SEED=${DAGGER_SEED:-100}
TRAIN_SEED=${DAGGER_TRAIN_SEED:-2001}
BASE=${DAGGER_BASE:-$R/endomotion}
TASKS=${DAGGER_TASKS:-ureteroscopy esophagoscopy ercp}
PICK=${DAGGER_PICK:-last}
DEV_EPISODES=${DAGGER_DEV_EPISODES:-8}
CURVE=${DAGGER_CURVE_OUT:-results/learning_curve}
RECIPE_TAG=dagger
source scripts/recipe_lib.sh
label_args >/dev/null  # RECIPE_WALL_STOP and RECIPE_TARGET_DISTANCE checked before any work
if [ "$DRIVER" = checkpoints/endowam_small ] && [ "${RECIPE_TARGET_DISTANCE:-apparent}" != depth ]; then
  echo "note: checkpoints/endowam_small was trained on RECIPE_TARGET_DISTANCE=depth labels; this run labels with" \
       "'${RECIPE_TARGET_DISTANCE:-apparent}' (set RECIPE_TARGET_DISTANCE=depth to fine-tune it on its own labels)" >&2
fi
for v in EPISODES STEPS BC_STEPS SEED TRAIN_SEED DEV_EPISODES; do require_whole "DAGGER_$v" "${!v}"; done
if [ "$STEPS" -lt 4 ] || [ "$EPISODES" -lt 1 ] || [ "$DEV_EPISODES" -lt 1 ]; then
  echo "error: need DAGGER_STEPS >= 4 (a checkpoint every STEPS/4), DAGGER_EPISODES >= 1 and DAGGER_DEV_EPISODES >= 1" >&2; exit 2
fi
case "$NOISE" in realistic|off) ;; *) echo "error: RECIPE_DETECTOR_NOISE must be realistic or off, got '$NOISE'" >&2; exit 2 ;; esac
for t in $TASKS; do
  case "$t" in ureteroscopy|esophagoscopy|ercp) ;;
    *) echo "error: DAGGER_TASKS must name procedures of ureteroscopy esophagoscopy ercp, got '$t'" >&2; exit 2 ;;
  esac
done
[ -n "${TASKS// /}" ] || { echo "error: DAGGER_TASKS is empty: name at least one procedure" >&2; exit 2; }
case "$PICK" in last|dev_best) ;; *) echo "error: DAGGER_PICK must be last or dev_best, got '$PICK'" >&2; exit 2 ;; esac
require_label DAGGER_LABEL "$LABEL"
require_curve_out DAGGER_CURVE_OUT "$CURVE"
for d in "$R" "$W" "$BASE" "$CURVE"; do
  case "$d" in /*) echo "error: RECIPE_DIR, DAGGER_DIR, DAGGER_BASE and DAGGER_CURVE_OUT must be relative to the checkout" >&2; exit 2 ;; esac
done
if [ "$BASE" != "$R/endomotion" ] && [ ! -f "$BASE/meta/info.json" ]; then
  echo "error: DAGGER_BASE=$BASE is no finished LeRobotDataset (no meta/info.json): give a previous iteration's aggregate" >&2
  exit 2
fi
if [ ! -f "$DRIVER/model.safetensors" ]; then
  echo "error: DAGGER_DRIVER=$DRIVER holds no model.safetensors (a pretrained_model dir, e.g. checkpoints/endowam_small)" >&2
  exit 2
fi
# A driver saved under bfloat16 autocast (the shipped map checkpoints) on a CPU that only emulates
# bfloat16: its rollouts and the fine-tune run in float32 (the same weights; the fine-tune's
# checkpoints then save use_amp false) and the script says so; DAGGER_BFLOAT16=1 keeps bfloat16.
driver_opts=() train_opts=()
case "${DAGGER_BFLOAT16:-0}" in 0|1) ;; *) echo "error: DAGGER_BFLOAT16 must be 0 or 1, got '${DAGGER_BFLOAT16}'" >&2; exit 2 ;; esac
emulated=$(amp_emulated "$DRIVER")
if [ "$emulated" = yes ]; then
  if [ "${DAGGER_BFLOAT16:-0}" = 1 ]; then
    echo "note: this CPU emulates bfloat16 (no AVX512-BF16/AMX): DAGGER_BFLOAT16=1 keeps $DRIVER's use_amp, several times slower" >&2
  else
    driver_opts=(--driver-option use_amp=false) train_opts=(--policy.use_amp=false)
    echo "note: this CPU emulates bfloat16 (no AVX512-BF16/AMX): $DRIVER drives and is fine-tuned in float32" \
         "(--driver-option use_amp=false, --policy.use_amp=false); DAGGER_BFLOAT16=1 keeps bfloat16" >&2
  fi
fi
mkdir -p "$W"
t0=$(date +%s)

stamp "BC datasets (as scripts/train_endowam.sh builds them)"
recipe_datasets "$R" "${RECIPE_EPISODES:-20}" "$NOISE"
stamp "on-policy data: $EPISODES rollouts per procedure ($TASKS) from seed $SEED driven by $DRIVER (beta $BETA), merged after $BASE"
.venv/bin/endowam-build-dataset $(label_args) --root "$W/aggregate" --repo-id local/endomotion_dagger \
  --tasks $TASKS --episodes-per-task "$EPISODES" --seed "$SEED" --num-workers 2 --detector-noise "$NOISE" \
  --driver-policy "$DRIVER" --driver-beta "$BETA" --base-dataset "$BASE" ${driver_opts[@]+"${driver_opts[@]}"}

t_data=$(date +%s)
stamp "fine-tuning $DRIVER on the aggregate (batch 16)"
train_or_resume "$W/train" "$STEPS" --policy.path="$DRIVER" \
  --dataset.repo_id=local/endomotion_dagger --dataset.root="$W/aggregate" \
  --batch_size=16 --num_workers=1 --save_freq=$((STEPS / 4)) --log_freq=100 \
  --env_eval_freq=0 --policy.device=cpu --policy.push_to_hub=false --seed="$TRAIN_SEED" --job_name=endowam_small_dagger \
  ${train_opts[@]+"${train_opts[@]}"}

t_train=$(date +%s)
stamp "learning curve"
OMP_NUM_THREADS=1 .venv/bin/endowam-learning-curve --train-dir "$W/train" --heldout "$R/heldout" \
  --out "$CURVE" --episodes "$DEV_EPISODES" --seed 3000 --work-dir "$W/learning_curve" \
  --label "$LABEL" --step-offset "$BC_STEPS"

final="$W/train/checkpoints/$(printf %06d "$STEPS")/pretrained_model" step=$STEPS which=""
if [ "$PICK" = dev_best ]; then
  best=$(.venv/bin/python -m lerobot_endowam.benchmark.learning_curve --best "$CURVE.json" "$LABEL" "$W/train")
  read -r step final <<< "$best"
  if [ ! -f "$final/model.safetensors" ]; then echo "error: the dev-best pick gave '$best', no checkpoint" >&2; exit 1; fi
  which="  # this checkpoint: its step $step of $STEPS, the most successes on the learning curve's dev seeds"
  stamp "dev-best checkpoint: step $step"
fi
recipe_card_once "$final" --dataset "$W/aggregate" --heldout "$R/heldout" --steps "$step" --episodes "$EPISODES" \
  --batch-size 16 --data-seconds $((t_data - t0)) --train-seconds $((t_train - t_data)) --base "$DRIVER" \
  --command "RECIPE_DIR=$R RECIPE_EPISODES=${RECIPE_EPISODES:-20} DAGGER_DRIVER=$DRIVER DAGGER_BC_STEPS=$BC_STEPS DAGGER_STEPS=$STEPS DAGGER_EPISODES=$EPISODES DAGGER_BETA=$BETA DAGGER_SEED=$SEED DAGGER_TRAIN_SEED=$TRAIN_SEED DAGGER_BASE=$BASE DAGGER_TASKS='$TASKS' DAGGER_PICK=$PICK DAGGER_DIR=$W DAGGER_LABEL=$LABEL DAGGER_DEV_EPISODES=$DEV_EPISODES DAGGER_CURVE_OUT=$CURVE DAGGER_BFLOAT16=${DAGGER_BFLOAT16:-0} ./scripts/dagger_endowam.sh$which"
ship "$final" "$SHIP" DAGGER_SHIP || exit 0
stamp "done"
