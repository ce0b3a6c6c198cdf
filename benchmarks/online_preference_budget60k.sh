#!/usr/bin/env bash
# Issue 14: is the policy budget the shortfall? the standardised oracle-online row and the dense reward at 60K frames,
# reach seed 0, in one run (the session-10 command's schedule otherwise). Rerun to resume.
# CRITIC=<a finetune run> adds the critic-online row (standardised, the binary verdict in both orders) to the same
# run directory; the rows already finished are kept (session 14: CRITIC=/work/fresh12/runs/pipeline/critic, D9).
set -e
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
teachers=(--online-teachers oracle)
if [ -n "${CRITIC:-}" ]; then
  teachers=(--online-teachers oracle,criticgpt --critic-run "$CRITIC" --critic-verdict direct)
fi
rlaif compare-rewards --out runs/budget60k --tasks reach --seeds 0 --frames 60000 --eval-every 2000 \
  --eval-episodes 5 --rewards env,preference "${teachers[@]}" --oracle-margin 0 --segment 125 --segment-stride 5 \
  --feedback-every 3000 --feedback-pairs 32 --feedback-budget 256 --online-epochs 10 --online-fit-frames 10 \
  --workers 2 --reward-normalise --no-progress
