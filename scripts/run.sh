#!/usr/bin/env bash
# The main job on its embedded default: the whole CPU pipeline (rlaif pipeline --preset cpu) into
# runs/pipeline, its report, and then its results copied into benchmarks/results/pipeline_cpu/ (the files the
# README and docs read: benchmarks/publish_pipeline.py). Rerun to resume. With arguments, they go to
# `rlaif pipeline` and nothing is copied (e.g. `bash scripts/run.sh --preset smoke --out runs/smoke`).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$ROOT"
if [ "$#" -gt 0 ]; then exec "$VENV/bin/rlaif" pipeline "$@"; fi
"$VENV/bin/rlaif" pipeline --preset cpu --out runs/pipeline
exec "$VENV/bin/python" benchmarks/publish_pipeline.py runs/pipeline
