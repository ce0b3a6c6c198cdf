#!/usr/bin/env bash
# The online-preference comparison (issue 14, seed Figure 3): on tasks the critic never saw in fine-tuning, SAC on
# state for FRAMES frames with the env's dense reward, sparse success, compact LIV, the critic-labelled reward model
# trained offline (critic-offline), and the reward model learnt online from labels on the agent's own segments,
# taught by the critic (critic-online) or by the ground-truth rule with no tie margin (oracle-online, the upper bound:
# PEBBLE's scripted teacher).
#
#   bash benchmarks/online_preference.sh CRITIC_RUN [OUT] [TASKS] [SEEDS]
#
# CRITIC_RUN is a `rlaif finetune` run (e.g. the pipeline's RUN/critic). Its verdicts are read after the binary
# judgement prompt (VERDICT=direct, one forward pass per pair and order; needs a critic fine-tuned with
# --binary-share, as the cpu preset's is); VERDICT=scored reads them after the generated critique (older critics).
# Everything is resumable: rerun the same
# command after a kill. Results: OUT/results.{json,md}, OUT/success_curves.png, OUT/frames_strip_TASK.png, copied to
# benchmarks/results/online_preference/.
set -euo pipefail
CRITIC=${1:?usage: bash benchmarks/online_preference.sh CRITIC_RUN [OUT] [TASKS] [SEEDS]}
OUT=${2:-runs/online_preference}
TASKS=${3:-reach,reach-wall}
SEEDS=${4:-0,1,2}
FRAMES=${FRAMES:-10000}
VERDICT=${VERDICT:-direct}
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
for task in ${TASKS//,/ }; do
  # critic-offline: the pipeline's train-reward stage (cpu preset) on this task, labelled by the critic
  if [ ! -f "$OUT/reward/$task/metrics.json" ]; then
    rlaif train-reward --out "$OUT/reward/$task" --task "$task" --critic criticgpt --critic-run "$CRITIC" \
      --episodes 30 --image-size 64 --segment-frames 50 --train-pairs 200 --val-pairs 100 --epochs 4 --workers 2 \
      --critic-verdict "$VERDICT" --critic-swap --no-progress
  fi
done
# one segment = 125 env steps (250 Meta-World steps, the critic's training segments) seen as 25 frames
rlaif compare-rewards --out "$OUT" --tasks "$TASKS" --seeds "$SEEDS" --frames "$FRAMES" --eval-every 2000 \
  --eval-episodes 5 --rewards env,sparse,liv,reward_model,online --reward-models "critic=$OUT/reward/{task}/reward_model" \
  --liv "$OUT/reward/{task}/liv" --online-teachers criticgpt,oracle --oracle-margin 0 --critic-run "$CRITIC" --segment 125 \
  --critic-verdict "$VERDICT" --segment-stride 5 --feedback-every 1000 --feedback-pairs 32 --feedback-budget 256 --no-progress
mkdir -p benchmarks/results/online_preference
cp "$OUT"/results.json "$OUT"/results.md "$OUT"/success_curves.png "$OUT"/feedback_rounds.png "$OUT"/frames_strip_*.png \
  benchmarks/results/online_preference/
