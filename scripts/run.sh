#!/usr/bin/env bash
# The main job on its embedded default: the whole CPU pipeline (rlaif pipeline --preset cpu) into
# runs/pipeline, then its report. Rerun to resume. Extra arguments go to the command.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$ROOT"
exec "$VENV/bin/rlaif" pipeline "$@"
