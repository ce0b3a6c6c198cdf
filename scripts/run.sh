#!/usr/bin/env bash
# The main job on its embedded default. Extra arguments go to the command.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$ROOT"
exec "$VENV/bin/rlaif" dataset "$@"
