#!/usr/bin/env bash
# The policy comparison of the seed paper's Figure 3 on tasks the critic never saw: SAC on state for FRAMES frames
# with the env's dense reward, sparse success, compact LIV and, with CRITIC set, the critic-labelled reward model
# trained offline (critic-offline); then the reward learnt online from labels on the agent's own segments, taught by
# the ground truth (oracle-online: PEBBLE's scripted teacher, the larger summed dense reward) and, with CRITIC set,
# by the critic (critic-online), both with the same reward model and schedule (the design chosen on training
# tasks by benchmarks/online_design.sh):
#   - the reward model reads the state and the action (an MLP, 2 x 128), the teacher what it reads (the critic
#     watches the video, so its rows render; the oracle's do not);
#   - 512 labels in rounds of 64 spread evenly from the end of the seed phase to the end of the run, the first
#     round uniform, then B-Pref's disagreement; each refit over every label until 97% training accuracy or 10
#     passes;
#   - every learnt reward standardised to a standard deviation of 5 per env step (the dense reward's scale early
#     in training), so SAC's temperature and learning rates keep their meaning;
#   - the final success over 50 deterministic episodes (not rendered), the mean of the last 5 evaluations beside it.
#
#   [CRITIC=RUN/critic] bash benchmarks/online_preference.sh [OUT] [TASKS] [SEEDS]
#
# CRITIC is a `rlaif finetune` run (e.g. `rlaif pipeline --out runs/pipeline --stages dataset,finetune`'s
# runs/pipeline/critic); its verdicts are read after the binary judgement prompt in both orders. Everything is
# resumable: rerun the same command after a kill; runs with a metrics.json are kept. Results: OUT/results.{json,md},
# OUT/success_curves.png (Figure 3), OUT/frames_strip_TASK.png (Figure 4), OUT/feedback_rounds.png, copied to
# benchmarks/results/online_preference/.
set -euo pipefail
OUT=${1:-runs/online_preference}
TASKS=${2:-reach,reach-wall}
SEEDS=${3:-0,1,2,3,4}
CRITIC=${CRITIC:-}
FRAMES=${FRAMES:-30000}
WORKERS=${WORKERS:-2}
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}

REWARDS=env,sparse,liv,preference
TEACHERS=oracle
CRITIC_ARGS=()
if [ -n "$CRITIC" ]; then
  for task in ${TASKS//,/ }; do
    # critic-offline: the pipeline's train-reward stage (cpu preset) on this task, labelled by the critic
    if [ ! -f "$OUT/reward/$task/metrics.json" ]; then
      rlaif train-reward --out "$OUT/reward/$task" --task "$task" --critic criticgpt --critic-run "$CRITIC" \
        --critic-verdict direct --critic-swap --no-progress
    fi
  done
  REWARDS=env,sparse,liv,reward_model,preference
  TEACHERS=oracle,criticgpt
  CRITIC_ARGS=(--reward-models "critic=$OUT/reward/{task}/reward_model" --critic-run "$CRITIC" --critic-verdict direct)
fi
rlaif compare-rewards --out "$OUT" --tasks "$TASKS" --seeds "$SEEDS" --frames "$FRAMES" --seed-frames 2000 \
  --eval-every 3000 --eval-episodes 5 --final-eval-episodes 50 --rewards "$REWARDS" --online-teachers "$TEACHERS" \
  --reward-input state_action --oracle-rule return --oracle-margin 0 --segment 125 --segment-stride 5 \
  --feedback-every 0 --feedback-pairs 64 --feedback-budget 512 --online-epochs 10 --reward-hidden 128 \
  --reward-depth 2 --reward-lr 0.001 --reward-batch 128 --reward-normalise --reward-std 5 \
  --workers "$WORKERS" --no-progress "${CRITIC_ARGS[@]}"
mkdir -p benchmarks/results/online_preference
cp "$OUT"/results.json "$OUT"/results.md "$OUT"/success_curves.png "$OUT"/frames_strip_*.png \
  benchmarks/results/online_preference/
[ -f "$OUT/feedback_rounds.png" ] && cp "$OUT/feedback_rounds.png" benchmarks/results/online_preference/
