#!/usr/bin/env bash
# Main job: install (idempotent), then run the demo assembly. Extra args go to `m2s-cell demo`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/m2s-cell demo "$@"
