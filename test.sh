#!/usr/bin/env bash
# The test suite on a fresh machine: set up what is missing, lint, then every test (slow and hil included).
set -euo pipefail
cd "$(dirname "$0")"
source scripts/bootstrap.sh
ruff check .
exec python -m pytest -q "$@"
