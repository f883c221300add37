#!/usr/bin/env bash
# The main job on a CPU: set up, then evaluate the best shipped EndoWAM checkpoint
# (checkpoints/endowam_small_map_dagger3, made by scripts/train_endowam_map.sh) with lerobot-eval
# under the viewpoint protocol (32 episodes per procedure, seeds 1000-1031), next to the classical
# lumen_servo and the privileged expert, measure parameters and control rate, and print Table 1.
# Work files land in outputs/demo, the tables and one rollout video per procedure and policy in
# outputs/demo/results. Rerunning resumes. DEMO_EVAL_EPISODES changes the episodes per procedure.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
# The checkpoint runs under bfloat16 autocast (use_amp), as it was evaluated. A CPU without bfloat16
# arithmetic emulates it: say so before the long wait, with what was measured on such a CPU.
if ! .venv/bin/python -c 'import sys; from lerobot_endowam.policies.endowam.modeling_endowam import cpu_has_bfloat16; sys.exit(not cpu_has_bfloat16())' 2>/dev/null; then
  echo "[demo] this CPU has no bfloat16 arithmetic (AVX512-BF16/AMX): torch emulates it, and EndoWAM's evaluation" \
       "runs about 3x slower than in float32 (32 ureteroscopy episodes: 882 s against 269 s on a 2-core AVX2 EPYC)," \
       "so the demo may take up to about 45 minutes there, not 6-7. DEMO_EVAL_EPISODES=8 runs a shorter one." >&2
fi
.venv/bin/endowam-benchmark --profile demo --policies lumen_servo endowam_map_dagger3 --no-zero-shot \
  --checkpoint endowam_map_dagger3=checkpoints/endowam_small_map_dagger3 --trials "${DEMO_EVAL_EPISODES:-32}" \
  --work-dir outputs/demo --output-dir outputs/demo/results "$@"
