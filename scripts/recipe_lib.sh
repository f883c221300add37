# Shared by scripts/train_endowam.sh and scripts/dagger_endowam.sh (sourced, not run).

stamp() { echo "[${RECIPE_TAG:-recipe} $(date -u +%H:%M:%S)] $*"; }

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
}
