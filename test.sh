#!/usr/bin/env bash
# The test suite on a fresh machine: set up what is missing, lint, then every test (slow and hil included).
# A test that hangs past its limit is stopped by the watchdog in tests/conftest.py; its stacks are printed here.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/bootstrap.sh
ruff check .
export SANAV_TEST_WATCHDOG_FILE=${SANAV_TEST_WATCHDOG_FILE:-${TMPDIR:-/tmp}/sanav-hung-test-$$.txt}
rm -f "$SANAV_TEST_WATCHDOG_FILE"
status=0
python -m pytest -q "$@" || status=$?
# The file always names the running test; only a watchdog that fired adds faulthandler's "Timeout (" dump
# (where pytest-timeout stopped the test itself, its own dump is already in the output above).
if [[ $status -ne 0 ]] && grep -qs '^Timeout (' "$SANAV_TEST_WATCHDOG_FILE"; then
  echo "--- a test hung; the watchdog's dump ($SANAV_TEST_WATCHDOG_FILE):" >&2
  cat "$SANAV_TEST_WATCHDOG_FILE" >&2
fi
exit "$status"
