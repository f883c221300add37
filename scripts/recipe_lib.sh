# Shared by scripts/train_endowam.sh and scripts/dagger_endowam.sh (sourced, not run).

stamp() { echo "[${RECIPE_TAG:-recipe} $(date -u +%H:%M:%S)] $*"; }

# require_whole NAME VALUE: VALUE (what the variable NAME was set to) is a whole number, or exit 2
# naming NAME, the variable the user sets.
require_whole() {
  case "$2" in
    ''|*[!0-9]*) echo "error: $1 must be a non-negative integer, got '$2'" >&2; exit 2 ;;
    0?*) echo "error: $1 must be written without leading zeros, got '$2' (bash reads 010 as 8)" >&2; exit 2 ;;
  esac
}

# require_label NAME VALUE: VALUE is a learning-curve run's name (letters, digits or _), or exit 2.
require_label() {
  case "$2" in ''|*[!A-Za-z0-9_]*) echo "error: $1 must be letters, digits or _, got '$2'" >&2; exit 2 ;; esac
}

# require_curve_out NAME VALUE: VALUE is endowam-learning-curve's --out, the <out> of <out>.json and
# <out>.png (a suffix would be replaced there, and the scripts read <out>.json), or exit 2.
require_curve_out() {
  case "$(basename "$2")" in *.*) echo "error: $1 names <out> of <out>.json and <out>.png, without a suffix; got '$2'" >&2; exit 2 ;; esac
}

# train_or_resume DIR STEPS ARGS...: continue the lerobot-train run in DIR from its last checkpoint,
# or start it with ARGS (one torch thread: on 2 cores contended threads stall); a DIR that holds
# no checkpoint to resume from is refused, never deleted.
train_or_resume() {
  local dir=$1 steps=$2
  shift 2
  local last="$dir/checkpoints/last/pretrained_model/train_config.json"
  if [ -f "$last" ]; then
    stamp "training: resuming from $(readlink "$dir/checkpoints/last" || echo last)"
    OMP_NUM_THREADS=1 .venv/bin/lerobot-train --config_path="$last" --resume=true --steps="$steps"
  elif [ -e "$dir" ]; then
    echo "error: $dir exists but holds no checkpoint to resume from; move it away (nothing is deleted)" >&2
    exit 1
  else
    stamp "training: $steps steps"
    OMP_NUM_THREADS=1 .venv/bin/lerobot-train "$@" --steps="$steps" --output_dir="$dir"
  fi
}

# ship FINAL SHIP VAR: copy a pretrained_model's weights, config, processors and train config (no
# optimizer state) to SHIP. Returns 1 when SHIP already holds these weights (nothing to do); a
# different checkpoint there is refused (VAR names the variable that picks another folder).
ship() {
  local final=$1 dest=$2 var=$3
  if [ -e "$dest/model.safetensors" ]; then
    if cmp -s "$final/model.safetensors" "$dest/model.safetensors"; then
      stamp "$dest already holds these weights"
      return 1
    fi
    echo "error: $dest already holds another checkpoint; remove it or set $var=<dir> (nothing is overwritten)" >&2
    exit 1
  fi
  stamp "shipping $final -> $dest (weights, config, processors; no optimizer state)"
  mkdir -p "$dest"
  cp "$final"/config.json "$final"/model.safetensors "$final"/policy_*processor* "$final"/train_config.json "$dest"/
  if [ -f "$final/endowam_recipe.json" ]; then cp "$final/endowam_recipe.json" "$dest"/; fi
}

# recipe_card_once FINAL ARGS...: the recipe card (lerobot_endowam.benchmark.recipe_card ARGS) beside
# FINAL's weights unless it is there: written once, when a run first completes (a resumed run's wall
# times would count only its last part), and before the weights ship, so a refused card stops the
# script there and a rerun tries it again.
recipe_card_once() {
  local final=$1
  shift
  if [ ! -f "$final/endowam_recipe.json" ]; then
    .venv/bin/python -m lerobot_endowam.benchmark.recipe_card --out "$final/endowam_recipe.json" --checkpoint "$final" "$@"
  fi
}

# recipe_settings: the behaviour-cloning recipe's settings from RECIPE_* (W EPISODES STEPS BATCH
# NOISE), each checked; shared by train_endowam.sh and train_baseline.sh, so that a baseline trains
# on the same data and budget.
recipe_settings() {
  W=${RECIPE_DIR:-outputs/recipe}
  EPISODES=${RECIPE_EPISODES:-20}
  STEPS=${RECIPE_STEPS:-6000}
  BATCH=${RECIPE_BATCH:-16}
  NOISE=${RECIPE_DETECTOR_NOISE:-off}
  local v
  for v in EPISODES STEPS BATCH; do
    case "${!v}" in ''|*[!0-9]*) echo "error: RECIPE_$v must be a positive integer, got '${!v}'" >&2; exit 2 ;; esac
  done
  if [ "$STEPS" -lt 6 ] || [ "$BATCH" -lt 1 ] || [ "$EPISODES" -lt 1 ]; then
    echo "error: need RECIPE_STEPS >= 6 (a checkpoint every STEPS/6), RECIPE_BATCH >= 1, RECIPE_EPISODES >= 1" >&2
    exit 2
  fi
  case "$NOISE" in realistic|off) ;; *) echo "error: RECIPE_DETECTOR_NOISE must be realistic or off, got '$NOISE'" >&2; exit 2 ;; esac
  label_args >/dev/null
  case "$W" in /*) echo "error: RECIPE_DIR must be relative to the checkout (it is written into the shipped train config)" >&2; exit 2 ;; esac
}

# fast_args: EndoWAM's speed options from RECIPE_FAST (off | on: compiled transformer blocks and
# bfloat16 autocast, endowam-speed's `fast` set-up; on only for a CPU with bfloat16 arithmetic,
# where torch does not emulate it, or refused).
fast_args() {
  case "${RECIPE_FAST:-off}" in
    off) ;;
    on)
      if ! .venv/bin/python -c "from lerobot_endowam.precision import cpu_has_bfloat16 as f; raise SystemExit(not f())"; then
        echo "error: RECIPE_FAST=on needs a CPU with bfloat16 arithmetic (AVX512-BF16 or AMX); this one emulates it and a step would be an order of magnitude slower" >&2
        exit 2
      fi
      echo "--policy.compile_model=true --policy.use_amp=true" ;;
    *) echo "error: RECIPE_FAST must be on or off, got '${RECIPE_FAST}'" >&2; exit 2 ;;
  esac
}

# amp_emulated CKPT: prints yes when the pretrained_model folder CKPT runs under bfloat16 autocast (its
# config's use_amp) and this CPU has no bfloat16 arithmetic (no AVX512-BF16/AMX), where torch emulates
# it (a training step of the small preset 11x, an evaluation 3.3x slower than float32), else no; a
# config or a check that cannot be read stops the script.
amp_emulated() {
  if [ ! -f "$1/config.json" ]; then echo no; return 0; fi  # a pixel-probe driver (one file) has no such config
  local answer
  answer=$(.venv/bin/python - "$1/config.json" <<'PY'
import json, sys
if not json.load(open(sys.argv[1])).get("use_amp"):
    print("no")
else:
    from lerobot_endowam.precision import cpu_has_bfloat16  # torch alone
    print("no" if cpu_has_bfloat16() else "yes")
PY
  ) || { echo "error: could not read $1/config.json or this CPU's bfloat16 support" >&2; exit 1; }
  echo "$answer"
}

# label_args: the labelling rule's build options from RECIPE_WALL_STOP (on | off: the rule's
# depth-read wall stop on advancing) and RECIPE_TARGET_DISTANCE (apparent | depth: how the annotator
# reads the target's distance; depth gives the shipped checkpoint's labels), for every build of a
# recipe, its DAgger aggregates included.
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

# recipe_datasets DIR EPISODES NOISE: the recipe's EndoMotion build (EPISODES trajectories per
# procedure from seed 0 x 8 rolls) and its held-out build (2 per procedure from seed 5000) under
# DIR; a finished build is found and left alone, an interrupted one resumes.
recipe_datasets() {
  local dir=$1 episodes=$2 noise=$3 labels
  labels=$(label_args)
  stamp "dataset: $episodes trajectories per procedure x 8 rolls, detector noise $noise, wall stop ${RECIPE_WALL_STOP:-on}, target distance ${RECIPE_TARGET_DISTANCE:-apparent}"
  .venv/bin/endowam-build-dataset --root "$dir/endomotion" --repo-id local/endomotion \
    --episodes-per-task "$episodes" --seed 0 --num-workers 2 --detector-noise "$noise" $labels
  stamp "held-out dataset: 2 trajectories per procedure from seed 5000"
  .venv/bin/endowam-build-dataset --root "$dir/heldout" --repo-id local/heldout \
    --episodes-per-task 2 --seed 5000 --num-workers 2 --detector-noise "$noise" $labels
}
