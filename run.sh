#!/usr/bin/env bash
# The main job on a fresh machine: set up what is missing, then evaluate the shipped controller in simulation.
# Extra arguments go to `sanav eval` (e.g. ./run.sh --scenario room_crossing --episodes 50).
set -euo pipefail
cd "$(dirname "$0")"
source scripts/bootstrap.sh
exec sanav eval --scenario dynamic8 --episodes 50 --seed 0 "$@"
