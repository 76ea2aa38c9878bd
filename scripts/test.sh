#!/usr/bin/env bash
# Set up (idempotent) and run the test suite. `--all` also runs the slow cases.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --dev
export SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
if [ "${1:-}" = "--all" ]; then shift; exec "${PYTHON:-python3}" -m pytest -q -m "" "$@"; fi
exec "${PYTHON:-python3}" -m pytest -q "$@"
