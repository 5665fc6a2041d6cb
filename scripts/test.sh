#!/usr/bin/env bash
# Test suite: install (idempotent), then pytest. "No tests collected" (exit 5) is a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh || exit 1
.venv/bin/python -m pytest -q "$@"
rc=$?
if [ "$rc" -eq 5 ]; then echo "no tests collected: failing"; exit 1; fi
exit "$rc"
