#!/usr/bin/env bash
# The inputs of the critic's design runs on folds of the 16 training tasks (benchmarks/critic_folds.py), every step
# resumable (rerun the same command after a kill; finished episodes and runs are kept):
#   1. OUT/store128: 30 graded episodes per training task over the 5 quality levels at 128 px, every 5th step kept
#      (the store the folds and their ceilings are built from);
#   2. OUT/store128_dr: the same episodes (same plan and seed, so the same states) recorded with render-time domain
#      randomisation (--appearance 0.3) and each frame's layout (--segmentation 8): the variants preset-dr and
#      preset-seg read it through --appearance-store / --segment-store;
#   3. OUT/agent_runs: dense-reward SAC on state on each training task (30K frames, seed 0), its policy saved at
#      every evaluation and its simulator states kept (the agent's own segments, for bench_segment_labels.py);
#   4. 20 more episodes per training task in OUT/store128, played by those snapshots (the paper's trajectories:
#      SAC saved at different stages of training), beside the graded ones.
# The test tasks are never collected here.
#
#   bash benchmarks/critic_inputs.sh [OUT]      # STEPS=1,2 runs only those steps
set -euo pipefail
OUT=${1:-runs}
STEPS=${STEPS:-1,2,3,4}
WORKERS=${WORKERS:-2}
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
PLAN="--tasks train --episodes-per-task 30 --qualities 0,0.25,0.5,0.75,1 --image-size 128 --frame-stride 5"
TRAIN=plate-slide-side,button-press,button-press-topdown,door-open,door-close,drawer-open,drawer-close,window-open,window-close,push,pick-place,plate-slide,handle-press,faucet-open,faucet-close,dial-turn
step() { [[ ",$STEPS," == *",$1,"* ]]; }

step 1 && rlaif collect --out "$OUT/store128" $PLAN --workers "$WORKERS" --max-videos 1 --no-progress
step 2 && rlaif collect --out "$OUT/store128_dr" $PLAN --appearance 0.3 --segmentation 8 --workers "$WORKERS" \
  --max-videos 1 --no-progress
step 3 && DESIGNS=env TASKS=$TRAIN SEEDS=0 FRAMES=30000 WORKERS=$WORKERS EXTRA="--policy-snapshots --sim-state" \
  bash "$(dirname "${BASH_SOURCE[0]}")/online_design.sh" "$OUT/agent_runs"
step 4 && rlaif collect --out "$OUT/store128" --tasks train --episodes-per-task 20 --first-index 30 \
  --qualities 0,0.25,0.5,0.75,1 --policy "snapshots:$OUT/agent_runs/env" --image-size 128 --frame-stride 5 \
  --workers "$WORKERS" --max-videos 1 --no-progress
exit 0
