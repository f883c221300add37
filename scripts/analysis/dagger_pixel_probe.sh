#!/usr/bin/env bash
# DAgger with a frame CNN as the learner (endowam-analyze pixel_probe): a cheap try of an aggregation
# schedule before spending EndoWAM's training time on it. On a CPU:
#   0. the BC datasets (20 trajectories per procedure x 8 rolls and a held-out build; a finished build is left alone),
#      then the CNN trained on the BC build (every frame, PROBE_EPOCHS epochs) and driven on
#      PROBE_DAGGER_DEV_EPISODES dev seeds per procedure (16: 3000-3015; 8 cannot tell 4 from 6 of 24);
#   i. (i = 1..PROBE_DAGGER_ITERATIONS) iteration i-1's CNN rolls out PROBE_DAGGER_EPISODES training
#      seeds per procedure (from 100 + (i-1) x episodes), the expert's command executed instead at rate
#      beta = PROBE_DAGGER_BETA / 2^(i-1); the annotator + rule label the visited frames, 8 rolls, merged
#      after the previous aggregate; a new CNN trained from scratch on every (i+1)-th frame of it (about
#      as many frames and samples as iteration 0) and driven on the same dev seeds.
# Each iteration's curve and closed-loop report go to PROBE_DAGGER_OUT/iter<i>.json / .onpolicy.json|md;
# work files (datasets, the saved CNNs) to PROBE_DAGGER_DIR. Every stage resumes.
set -euo pipefail
cd "$(dirname "$0")/../.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
R=${RECIPE_DIR:-outputs/recipe_app}
W=${PROBE_DAGGER_DIR:-outputs/dagger_probe}
OUT=${PROBE_DAGGER_OUT:-results/analysis/pixel_probe/dagger}
ITERS=${PROBE_DAGGER_ITERATIONS:-2}
EPISODES=${PROBE_DAGGER_EPISODES:-20}
EPOCHS=${PROBE_EPOCHS:-4}
BETA=${PROBE_DAGGER_BETA:-0.5}
DEV=${PROBE_DAGGER_DEV_EPISODES:-16}
NOISE=${RECIPE_DETECTOR_NOISE:-off}

stamp() { echo "[dagger_probe $(date -u +%H:%M:%S)] $*"; }

# require_whole NAME VALUE: VALUE (what the variable NAME was set to) is a whole number, or exit 2.
require_whole() {
  case "$2" in
    ''|*[!0-9]*) echo "error: $1 must be a non-negative integer, got '$2'" >&2; exit 2 ;;
    0?*) echo "error: $1 must be written without leading zeros, got '$2' (bash reads 010 as 8)" >&2; exit 2 ;;
  esac
}

# The label options of every build here (RECIPE_WALL_STOP on|off, RECIPE_TARGET_DISTANCE apparent|depth).
label_args() {
  case "${RECIPE_WALL_STOP:-on}" in
    on) ;;
    off) echo "--no-wall-stop" ;;
    *) echo "error: RECIPE_WALL_STOP must be on or off, got '${RECIPE_WALL_STOP}'" >&2; exit 2 ;;
  esac
  case "${RECIPE_TARGET_DISTANCE:-apparent}" in
    apparent|depth) echo "--target-distance ${RECIPE_TARGET_DISTANCE:-apparent}" ;;
    *) echo "error: RECIPE_TARGET_DISTANCE must be apparent or depth, got '${RECIPE_TARGET_DISTANCE}'" >&2; exit 2 ;;
  esac
}

# recipe_datasets DIR EPISODES NOISE: the BC build (EPISODES trajectories per procedure from seed 0 x 8
# rolls) and its held-out build (2 per procedure from seed 5000) under DIR; a finished build is left
# alone, an interrupted one resumes.
recipe_datasets() {
  local dir=$1 episodes=$2 noise=$3 labels
  labels=$(label_args)
  .venv/bin/endowam-build-dataset --root "$dir/endomotion" --repo-id local/endomotion \
    --episodes-per-task "$episodes" --seed 0 --num-workers 2 --detector-noise "$noise" $labels
  .venv/bin/endowam-build-dataset --root "$dir/heldout" --repo-id local/heldout \
    --episodes-per-task 2 --seed 5000 --num-workers 2 --detector-noise "$noise" $labels
}
label_args >/dev/null  # RECIPE_WALL_STOP and RECIPE_TARGET_DISTANCE checked before any work
require_whole PROBE_DAGGER_ITERATIONS "$ITERS"
require_whole PROBE_DAGGER_EPISODES "$EPISODES"
require_whole PROBE_EPOCHS "$EPOCHS"
require_whole PROBE_DAGGER_DEV_EPISODES "$DEV"
if [ "$EPISODES" -lt 1 ] || [ "$EPOCHS" -lt 1 ] || [ "$DEV" -lt 1 ]; then
  echo "error: need PROBE_DAGGER_EPISODES, PROBE_EPOCHS and PROBE_DAGGER_DEV_EPISODES >= 1" >&2; exit 2
fi
if [ $((100 + ITERS * EPISODES)) -gt 1000 ]; then
  echo "error: the rollouts would reach seed $((100 + ITERS * EPISODES)); protocol seeds start at 1000" >&2; exit 2
fi
for d in "$R" "$W" "$OUT"; do
  case "$d" in /*) echo "error: RECIPE_DIR, PROBE_DAGGER_DIR and PROBE_DAGGER_OUT must be relative to the checkout" >&2; exit 2 ;; esac
done
mkdir -p "$W" "$OUT"

stamp "BC datasets"
recipe_datasets "$R" "${RECIPE_EPISODES:-20}" "$NOISE"

# probe ITERATION DATASET STRIDE: train, save and drive one CNN, unless its report exists.
probe() {
  local i=$1 data=$2 stride=$3 net="$W/iter$1.pt"
  if [ -f "$OUT/iter$i.onpolicy.json" ] && [ -f "$net" ]; then
    echo "iteration $i: $OUT/iter$i.onpolicy.json exists, kept"; return
  fi
  if [ -f "$net" ]; then
    echo "error: $net exists without its report (interrupted after training); remove it to redo iteration $i" >&2
    exit 2
  fi
  if [ -e "$OUT/iter$i.json" ] || [ -e "$OUT/iter$i.onpolicy.json" ]; then
    echo "error: $OUT holds iteration $i's results but $W holds no $net (another machine's run?);" \
      "set PROBE_DAGGER_OUT to another folder to reproduce them (nothing is overwritten)" >&2
    exit 2
  fi
  stamp "iteration $i: the CNN on $data (stride $stride), $EPOCHS epochs, then $DEV dev seeds per procedure"
  OMP_NUM_THREADS=2 .venv/bin/endowam-analyze pixel_probe --train "$data" --heldout "$R/heldout" --stride "$stride" \
    --epochs "$EPOCHS" --out "$OUT/iter$i.json" --save-net "$net" --closed-loop-episodes "$DEV" --no-progress
}

probe 0 "$R/endomotion" 1
base="$R/endomotion"
for i in $(seq 1 "$ITERS"); do
  beta=$(awk -v b="$BETA" -v i="$i" 'BEGIN { printf "%.4g", b / 2 ^ (i - 1) }')
  seed=$((100 + (i - 1) * EPISODES))
  stamp "iteration $i: $EPISODES rollouts per procedure from seed $seed driven by $W/iter$((i - 1)).pt (beta $beta)"
  .venv/bin/endowam-build-dataset $(label_args) --root "$W/aggregate$i" --repo-id "local/dagger_probe$i" \
    --episodes-per-task "$EPISODES" --seed "$seed" --num-workers 2 --detector-noise "$NOISE" \
    --driver-policy "$W/iter$((i - 1)).pt" --driver-beta "$beta" --base-dataset "$base" --no-progress
  probe "$i" "$W/aggregate$i" $((i + 1))
  base="$W/aggregate$i"
done
stamp "done"
