#!/usr/bin/env bash
# The policy comparison of the seed paper's Figure 3 on tasks the critic never saw: SAC on state for FRAMES frames
# with the env's dense reward, sparse success, compact LIV and, with CRITIC set, the critic-labelled reward model
# trained offline (critic-offline); then the reward learnt online from labels on the agent's own segments, taught by
# the ground truth (oracle-online: PEBBLE's scripted teacher, the larger summed dense reward) and, with CRITIC set,
# by the critic (critic-online), both with the same reward model and schedule (the design chosen on training
# tasks by benchmarks/online_design.sh; the defaults are E62's, adopted: 60K frames, 8 seeds, its record kept):
#   - the reward model reads the state (PEBBLE's MLP, 2 x 64; an ensemble of 3), the teacher what it reads (the
#     critic watches the video, so its rows render; the oracle's do not);
#   - 2048 labels on segments of 25 env steps, in 16 rounds of 128 spread evenly from the end of the seed phase
#     to the end of the run, the first round uniform, then B-Pref's disagreement; each refit over every label
#     until 97% training accuracy or 50 passes (lr 0.003, batch 64);
#   - the online reward is the ensemble's tanh-bounded mean as PEBBLE gives it (--online-reward-scale 1: a fixed
#     map, E45); the offline learnt rewards (LIV, critic-offline) are standardised to 5 per env step;
#   - the final success over 50 deterministic episodes (not rendered), the mean of the last 5 evaluations beside it.
#
#   [CRITIC=RUN/critic] [REWARDS=env,preference] bash benchmarks/online_preference.sh [OUT] [TASKS] [SEEDS]
#
# ALPHA_LR is SAC's temperature learning rate in every row (default 0.0001, PEBBLE's; 0.001 lets the temperature
# follow a reward of any scale within the run's updates, E52, but lowers the dense row on these tasks, E53).
# ONLINE_SCALE / ONLINE_PASSES / ONLINE_HIDDEN (the reward MLP's width) change the online rows' design (defaults 1 / 50
# / 64), ONLINE_ALPHA_END schedules their SAC temperature linearly from 0.1 to it over the run instead of
# learning it, ORACLE_TEMPERATURE gives the oracle's soft labels (train-policy's --oracle-temperature; with
# ONLINE_SCALE equal to it the agent gets the learnt reward at the dense reward's scale), ONLINE_WINDOW draws the
# online rows' queries from the replay's latest frames (train-policy's --feedback-window; default 5000, empty: the
# whole replay); TEACHER_RENDER=steps renders every env step of the critic-online rows into the replay instead of
# only the frames the critic is shown (default queries: the labels and results are the same to the digit, E66; a
# run started one way resumes only that way); a changed design needs its own OUT, RECORD (the record of finished
# runs, default benchmarks/results/online_preference_60k/finished) and RESULTS (where the tables and figures are
# copied, default benchmarks/results/online_preference_60k). The record's commands before E62 ran with the earlier
# defaults (30K frames, 5 seeds, a 2 x 128 MLP, no window, OUT/RECORD/RESULTS online_preference): see its note on
# commands.
#
# CRITIC is a `rlaif finetune` run (e.g. `rlaif pipeline --out runs/pipeline --stages dataset,finetune`'s
# runs/pipeline/critic); its verdicts are read after the binary judgement prompt in both orders. Everything is
# resumable: rerun the same command after a kill; runs with a metrics.json are kept. Results: OUT/results.{json,md},
# OUT/success_curves.png (Figure 3), OUT/frames_strip_TASK.png (Figure 4), OUT/feedback_rounds.png, copied to
# RESULTS.
set -euo pipefail
OUT=${1:-runs/online_preference_60k}
TASKS=${2:-reach,reach-wall}
SEEDS=${3:-0,1,2,3,4,5,6,7}
CRITIC=${CRITIC:-}
FRAMES=${FRAMES:-60000}
SCALE=${ONLINE_SCALE:-1}    # the online reward: SCALE x the ensemble's tanh-bounded mean
PASSES=${ONLINE_PASSES:-50}  # the most passes over the labels per refit
HIDDEN=${ONLINE_HIDDEN:-64}  # the width of the online reward MLP's 2 layers
ALPHA_LR=${ALPHA_LR:-0.0001}  # SAC's temperature learning rate, every row
ALPHA_END=()  # the online rows' temperature schedule, when set
[ -n "${ONLINE_ALPHA_END:-}" ] && ALPHA_END=(--online-alpha-end "$ONLINE_ALPHA_END")
WINDOW=()  # the online rows' query window, when set
ONLINE_WINDOW=${ONLINE_WINDOW-5000}  # empty: queries from the whole replay
[ -n "$ONLINE_WINDOW" ] && WINDOW=(--online-feedback-window "$ONLINE_WINDOW")
RENDER=${TEACHER_RENDER:-queries}  # critic-online: render only the frames the critic is shown (E66), or every step
SOFT=()  # the oracle's soft labels, when set
[ -n "${ORACLE_TEMPERATURE:-}" ] && SOFT=(--oracle-temperature "$ORACLE_TEMPERATURE")
WORKERS=${WORKERS:-2}
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}

# Finished runs are recorded (their metrics.json and final frames, a few KB) under RECORD, which is committed: a
# run recorded there is copied into OUT and not run again, so the comparison resumes on a fresh checkout.
# RECORD_ONLY=1 records the runs finished so far in OUT and stops (e.g. while the comparison goes on).
RECORD=${RECORD:-benchmarks/results/online_preference_60k/finished}
copy_finished() {  # SRC DST: every SRC/TASK/LABEL/seedN with a metrics.json that DST lacks
  [ -d "$1" ] || return 0
  (cd "$1" && find . -name metrics.json) | while read -r f; do
    d=$(dirname "$f")
    [ -f "$2/$d/metrics.json" ] && continue
    mkdir -p "$2/$d"
    cp "$1/$d/metrics.json" "$2/$d/"
    [ -f "$1/$d/final_frames.npz" ] && cp "$1/$d/final_frames.npz" "$2/$d/"
  done
}
if [ "${RECORD_ONLY:-0}" = 1 ]; then copy_finished "$OUT/runs" "$RECORD"; exit 0; fi
copy_finished "$RECORD" "$OUT/runs"

REWARDS=${REWARDS:-env,sparse,liv,preference}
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
  REWARDS=${REWARDS_CRITIC:-env,sparse,liv,reward_model,preference}
  TEACHERS=oracle,criticgpt
  CRITIC_ARGS=(--reward-models "critic=$OUT/reward/{task}/reward_model" --critic-run "$CRITIC" --critic-verdict direct)
fi
rlaif compare-rewards --out "$OUT" --tasks "$TASKS" --seeds "$SEEDS" --frames "$FRAMES" --seed-frames 2000 \
  --eval-every 3000 --eval-episodes 5 --final-eval-episodes 50 --rewards "$REWARDS" --online-teachers "$TEACHERS" \
  --reward-input state --oracle-rule return --oracle-margin 0 --segment 25 --segment-stride 1 \
  --feedback-every 0 --feedback-pairs 128 --feedback-budget 2048 --online-epochs "$PASSES" --reward-hidden "$HIDDEN" \
  --reward-depth 2 --reward-lr 0.003 --reward-batch 64 --reward-normalise --reward-std 5 \
  --online-reward-scale "$SCALE" \
  --alpha-lr "$ALPHA_LR" "${ALPHA_END[@]}" "${SOFT[@]}" "${WINDOW[@]}" --teacher-render "$RENDER" \
  --workers "$WORKERS" --no-progress "${CRITIC_ARGS[@]}"
RESULTS=${RESULTS:-benchmarks/results/online_preference_60k}
mkdir -p "$RESULTS"
copy_finished "$OUT/runs" "$RECORD"
cp "$OUT"/results.json "$OUT"/results.md "$OUT"/success_curves.png "$OUT"/frames_strip_*.png "$RESULTS"/
[ -f "$OUT/feedback_rounds.png" ] && cp "$OUT/feedback_rounds.png" "$RESULTS"/
