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
# WORKERS policy runs go at a time (one process each, seed by seed: seed 0 of every task and row first);
# critic-offline and oracle-online run on the first seed only (the issue asks for one seed of those rows;
# FIRST_SEED_ONLY=critic-offline runs oracle-online on every seed).
# The online reward update is PEBBLE's (every label so far, until 0.97 training accuracy) capped at
# ONLINE_EPOCHS passes, on SURF's temporal crops of FIT_FRAMES of the 25 segment frames (the update's cost
# scales with both; measured: a pass over 128 pairs 16.9 s vmapped, 7.9 s grouped, 3.2 s cropped to 10 frames).
# Everything is resumable: rerun the same command after a kill. Results: OUT/results.{json,md},
# OUT/success_curves.png, OUT/feedback_rounds.png, OUT/frames_strip_TASK.png, copied to
# benchmarks/results/online_preference/.
set -euo pipefail
CRITIC=${1:?usage: bash benchmarks/online_preference.sh CRITIC_RUN [OUT] [TASKS] [SEEDS]}
OUT=${2:-runs/online_preference}
TASKS=${3:-reach,reach-wall}
SEEDS=${4:-0,1,2}
FRAMES=${FRAMES:-30000}
VERDICT=${VERDICT:-direct}
WORKERS=${WORKERS:-2}
EVERY=${EVERY:-3000}
ONLINE_EPOCHS=${ONLINE_EPOCHS:-10}
FIT_FRAMES=${FIT_FRAMES:-10}
FIRST_SEED_ONLY=${FIRST_SEED_ONLY:-critic-offline,oracle-online}
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
for task in ${TASKS//,/ }; do
  # critic-offline: the pipeline's train-reward stage (cpu preset) on this task, labelled by the critic
  if [ ! -f "$OUT/reward/$task/metrics.json" ]; then
    rlaif train-reward --out "$OUT/reward/$task" --task "$task" --critic criticgpt --critic-run "$CRITIC" \
      --episodes 30 --image-size 64 --segment-frames 50 --train-pairs 200 --val-pairs 100 --epochs 4 --workers 2 \
      --critic-verdict "$VERDICT" --critic-swap --no-progress
  fi
done
# one segment = 125 env steps (250 Meta-World steps, the critic's training segments) seen as 25 frames; 8 rounds
# of 32 labels, every EVERY frames from the end of the seed phase
rlaif compare-rewards --out "$OUT" --tasks "$TASKS" --seeds "$SEEDS" --frames "$FRAMES" --eval-every 2000 \
  --eval-episodes 5 --rewards env,sparse,liv,reward_model,preference --reward-models "critic=$OUT/reward/{task}/reward_model" \
  --liv "$OUT/reward/{task}/liv" --online-teachers criticgpt,oracle --oracle-margin 0 --critic-run "$CRITIC" --segment 125 \
  --critic-verdict "$VERDICT" --segment-stride 5 --feedback-every "$EVERY" --feedback-pairs 32 --feedback-budget 256 \
  --online-epochs "$ONLINE_EPOCHS" --online-fit-frames "$FIT_FRAMES" --workers "$WORKERS" \
  --first-seed-only "$FIRST_SEED_ONLY" --no-progress
mkdir -p benchmarks/results/online_preference
cp "$OUT"/results.json "$OUT"/results.md "$OUT"/success_curves.png "$OUT"/feedback_rounds.png "$OUT"/frames_strip_*.png \
  benchmarks/results/online_preference/
