#!/usr/bin/env bash
# Is the policy budget the shortfall (E35)? the standardised oracle-online row and the dense reward at 60K frames,
# reach seed 0, in one run (benchmarks/online_preference.sh's schedule otherwise). Rerun to resume.
# CRITIC=<a finetune run> adds the critic-online row (standardised, the binary verdict in both orders); TEACHERS
# (default oracle, or oracle,criticgpt with CRITIC) picks the online rows and OUT (default runs/budget60k) the run
# directory; the rows already finished there are kept. The critic-online run of 2026-12-18: CRITIC=runs/pipeline/critic
# TEACHERS=criticgpt OUT=runs/budget60k_critic (the cpu pipeline's critic of that day, its vision targets centred and
# positions-weighted; the env row again as the same run's baseline).
set -e
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
teachers=(--online-teachers "${TEACHERS:-oracle}")
if [ -n "${CRITIC:-}" ]; then
  teachers=(--online-teachers "${TEACHERS:-oracle,criticgpt}" --critic-run "$CRITIC" --critic-verdict direct)
fi
rlaif compare-rewards --out "${OUT:-runs/budget60k}" --tasks reach --seeds 0 --frames 60000 --eval-every 2000 \
  --eval-episodes 5 --rewards env,preference "${teachers[@]}" --oracle-margin 0 --segment 125 --segment-stride 5 \
  --feedback-every 3000 --feedback-pairs 32 --feedback-budget 256 --online-epochs 10 --online-fit-frames 10 \
  --workers 2 --reward-normalise --no-progress
