#!/usr/bin/env bash
# The main job on a CPU: set up, then evaluate the best shipped EndoWAM checkpoint
# (checkpoints/endowam_small_map_dagger3, made by endowam-recipe recipes/endowam_small_map_dagger3.json) with lerobot-eval
# under the viewpoint protocol (32 episodes per procedure, seeds 1000-1031), next to the classical
# lumen_servo and the privileged expert, measure parameters and control rate, and print Table 1.
# Work files land in outputs/demo, the tables and one rollout video per procedure and policy in
# outputs/demo/results. Rerunning resumes. DEMO_EVAL_EPISODES changes the episodes per procedure.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
# The checkpoint was trained and evaluated under bfloat16 autocast (use_amp). A CPU without bfloat16
# arithmetic only emulates it (several times slower than float32; docs/performance.md), so there the
# demo runs the same weights in float32 and says so; DEMO_BFLOAT16=1 keeps bfloat16 anyway.
precision=()
bf16_check=0
# (0: bfloat16 in hardware, or a GPU, which endowam-benchmark picks when there is one; 3: emulated)
.venv/bin/python -c 'import sys, torch; from lerobot_endowam.precision import cpu_has_bfloat16; sys.exit(0 if torch.cuda.is_available() or cpu_has_bfloat16() else 3)' || bf16_check=$?
[ "$bf16_check" = 0 ] || [ "$bf16_check" = 3 ] || { echo "[demo] could not read the CPU's bfloat16 support (exit $bf16_check)" >&2; exit 1; }
if [ "$bf16_check" = 3 ]; then
  if [ "${DEMO_BFLOAT16:-0}" = 1 ]; then
    echo "[demo] this CPU emulates bfloat16 (no AVX512-BF16/AMX): DEMO_BFLOAT16=1 keeps it, about 3x slower" >&2
  else
    precision=(--policy-option endowam_map_dagger3:use_amp=false)
    for arg in "$@"; do  # the user's own option for it wins (endowam-benchmark refuses a key twice)
      case "$arg" in endowam_map_dagger3:use_amp=*) precision=() ;; esac
    done
    if [ ${#precision[@]} -gt 0 ]; then
      echo "[demo] this CPU emulates bfloat16 (no AVX512-BF16/AMX): EndoWAM runs in float32" \
           "(--policy-option endowam_map_dagger3:use_amp=false, recorded in its row); DEMO_BFLOAT16=1 keeps bfloat16" >&2
    fi
  fi
fi
.venv/bin/endowam-benchmark --profile demo --policies lumen_servo endowam_map_dagger3 --no-zero-shot \
  --checkpoint endowam_map_dagger3=checkpoints/endowam_small_map_dagger3 --trials "${DEMO_EVAL_EPISODES:-32}" \
  --work-dir outputs/demo --output-dir outputs/demo/results ${precision[@]+"${precision[@]}"} "$@"
