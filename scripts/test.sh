#!/usr/bin/env bash
# The test suite (default: everything not marked slow), in two pytest-xdist processes, one test file each at a
# time (--dist loadfile: a file's module fixtures are built once); RLAIF_TEST_WORKERS=0 runs it in one process.
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow`.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/setup.sh"
cd "$ROOT"
WORKERS="${RLAIF_TEST_WORKERS:-2}"
PARALLEL=()
if [ "$WORKERS" != "0" ]; then PARALLEL=(-n "$WORKERS" --dist loadfile); fi
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider "${PARALLEL[@]}" "$@"
