#!/usr/bin/env bash
# Design runs of the online preference loop on *training* tasks (the test tasks are read once, by
# benchmarks/online_preference.sh): each DESIGN is a set of `rlaif train-policy` flags, run for every TASK and
# SEED with SAC on state, WORKERS runs at a time (one core each). A run with a metrics.json is skipped and a killed
# one resumes from its checkpoint, so rerunning the same command finishes the set. Summary:
# `python benchmarks/online_design_summary.py OUT` (JSON and a markdown table).
#
#   DESIGNS=env,sa_ret_std5 TASKS=handle-press,button-press-topdown SEEDS=0,1,2 bash benchmarks/online_design.sh [OUT]
#
# EXTRA: flags that leave the computation alone, given to every run (e.g. EXTRA=--sim-state keeps the simulator
# states in the replay, so the critic can be judged on the agent's segments later: bench_segment_labels.py).
set -euo pipefail
OUT=${1:-runs/online_design}
DESIGNS=${DESIGNS:-env,sa_ret_std5}
TASKS=${TASKS:-handle-press,button-press-topdown}
SEEDS=${SEEDS:-0,1,2}
FRAMES=${FRAMES:-30000}
WORKERS=${WORKERS:-2}
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}

COMMON="--agent sac --frames $FRAMES --seed-frames 2000 --eval-every 3000 --eval-episodes 10 --final-eval-episodes 50
        --batch-size 128 --hidden-dim 256 --lr 0.0003 --update-every 2 --action-repeat 2 --image-size 64
        --no-eval-video --no-progress --threads 1"
# the online loop PEBBLE runs: the state-action reward MLP, the segment-return teacher, every label refit to 97%
# (every flag the designs rely on is given: the command's own defaults are the cpu preset's, which may change)
ONLINE="--reward preference --teacher oracle --segment 25 --segment-stride 1 --feedback-every 0 --feedback-pairs 64
        --reward-fit-frames none --selection disagreement --unsup-frames 0 --teacher-batch 16
        --reward-epochs 50 --reward-accuracy 0.97 --heldout-pairs 128 --reward-hidden 128 --reward-depth 2
        --reward-lr 0.003 --reward-batch 64"
# shorthands of the designs below: the return teacher with no margin, 2048 labels in rounds of 128, a fixed scale
# (followed by its value) and the refitted standardisation to std 5
RET="--oracle-rule return --oracle-margin 0"
L2048="--feedback-budget 2048 --feedback-pairs 128"
FIXED="--no-reward-normalise --reward-scale"
STD5="--reward-normalise --reward-std 5"
SA512="--reward-input state_action $RET --feedback-budget 512"  # the state-action designs' input, teacher, budget
flags() {
  case "$1" in
    env) echo "--reward env" ;;
    sparse) echo "--reward sparse" ;;
    # reward input, teacher rule and scale, one change at a time from sa_ret_std5
    # the first design: at most 10 passes per refit at lr 0.001, batch 128 (held-out agreement with the teacher
    # 0.79 after 10 passes on a run's 512 labels, 0.91 with 50 at lr 0.003, batch 64)
    sa_ret_std5_e10) echo "$ONLINE $SA512 $STD5 --reward-epochs 10 --reward-lr 0.001 --reward-batch 128" ;;
    sa_ret_std5) echo "$ONLINE $SA512 $STD5" ;;
    sa_ret_std1) echo "$ONLINE $SA512 --reward-normalise --reward-std 1" ;;
    sa_ret_raw) echo "$ONLINE $SA512" ;;
    sa_rule_std5) echo "$ONLINE --reward-input state_action --oracle-rule dataset --oracle-margin 0
      --feedback-budget 512 $STD5" ;;
    s_ret_std5) echo "$ONLINE --reward-input state $RET --feedback-budget 512 $STD5" ;;
    # the critic's segments (125 env steps = 250 Meta-World steps, seen every 5 steps), the rest as sa_ret_std5
    sa_ret_std5_seg125) echo "$ONLINE $SA512 $STD5 --segment 125 --segment-stride 5" ;;
    sa_ret_std5_b256) echo "$ONLINE --reward-input state_action $RET --feedback-budget 256 $STD5" ;;
    sa_ret_std5_unsup) echo "$ONLINE $SA512 $STD5 --unsup-frames 4000" ;;
    # more labels (the oracle's cost nothing to ask): 2048 in 16 rounds of 128, state-action and state inputs
    sa_ret_std5_l2048) echo "$ONLINE --reward-input state_action $RET $L2048 $STD5" ;;
    s_ret_std5_l2048) echo "$ONLINE --reward-input state $RET $L2048 $STD5" ;;
    # a fixed scale instead of the standardisation refitted each round: 5 x the tanh-bounded ensemble mean
    s_ret_scale5_l2048) echo "$ONLINE --reward-input state $RET $L2048 $FIXED 5" ;;
    s_ret_scale1_l2048) echo "$ONLINE --reward-input state $RET $L2048 $FIXED 1" ;;
    s_ret_scale1_l2048_p10) echo "$ONLINE --reward-input state $RET $L2048 $FIXED 1 --reward-epochs 10" ;;
    s_ret_scale5_l2048_p10) echo "$ONLINE --reward-input state $RET $L2048 $FIXED 5 --reward-epochs 10" ;;
    # SAC's temperature scheduled (linear from 0.1 to 0 over the run) instead of learned: wide early, narrow late
    s_ret_scale1_l2048_a0) echo "$ONLINE --reward-input state $RET $L2048 $FIXED 1 --alpha-end 0" ;;
    env_a0) echo "--reward env --alpha-end 0" ;;
    # the oracle's soft labels, sigmoid((R1 - R0) / 10), and the agent's reward x10: the dense reward's shape and scale
    # E46's design with the queries drawn from the latest 5,000 frames (10 episodes) of the replay
    s_ret_scale1_l2048_w5000) echo "$ONLINE --reward-input state $RET $L2048 $FIXED 1 --feedback-window 5000" ;;
    # E60's design with a reward MLP of 2 x 64 instead of 2 x 128: a refit's cost is its matmuls (E47: the same
    # agreement offline at 0.42x the fitting time)
    s_ret_scale1_l2048_w5000_h64) echo "$ONLINE --reward-input state $RET $L2048 $FIXED 1 --feedback-window 5000
      --reward-hidden 64" ;;
    s_soft10_scale10_l2048) echo "$ONLINE --reward-input state $RET --oracle-temperature 10 $L2048 $FIXED 10" ;;
    pix_ret_std5) echo "$ONLINE --reward-input pixels $RET --feedback-budget 512 $STD5" ;;
    *) echo "unknown design $1" >&2; return 1 ;;
  esac
}

jobs=()
for seed in ${SEEDS//,/ }; do
  for task in ${TASKS//,/ }; do
    for design in ${DESIGNS//,/ }; do
      run="$OUT/$design/$task/seed$seed"
      [ -f "$run/metrics.json" ] && continue
      cmd="rlaif train-policy --out $run --task $task --seed $seed $COMMON $(flags "$design") ${EXTRA:-}"
      jobs+=("$(echo $cmd) > $run.log 2>&1")  # one line: echo joins the flags' lines
      mkdir -p "$(dirname "$run")"
    done
  done
done
echo "[online_design] ${#jobs[@]} runs to do in $OUT"
printf '%s\n' "${jobs[@]}" | xargs -d '\n' -P "$WORKERS" -I{} bash -c '{}'
python "$(dirname "$0")/online_design_summary.py" "$OUT"
