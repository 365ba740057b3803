#!/usr/bin/env bash
# The main job on a fresh machine: set up what is missing, then run the whole simulated stack (router, sim
# world with fake drivers, safety supervisor, policy service) with the shipped policy for a few episodes.
# Extra arguments go to `sanav sim` (e.g. ./run.sh --scenario room_crossing --episodes 5 --viewer web).
set -euo pipefail
cd "$(dirname "$0")"
source scripts/bootstrap.sh
exec sanav sim "$@"
