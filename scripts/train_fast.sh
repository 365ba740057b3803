#!/usr/bin/env bash
# The shipped policy's recipe in one distillation run from scratch: every aid the eight stages of
# scripts/train_shipped.sh added one by one (the FOV-aware teacher with the wider gap and longer memory, the
# full teacher where obstacles cross, the moving search, the egocentric and target memories, a cosine rate in
# each round) from the first round on, 16 rounds of 24,000 steps and 2,000 updates. About 40 min on 2 cores;
# it reaches the shipped policy's level (README, "One run from scratch"). Stopped, the same command resumes it.
# Usage: scripts/train_fast.sh [RUN_DIR] [SEED] [EXTRA sanav distill flags...]
#   then: sanav eval-all --policy RUN_DIR/policy.pt
# Extra flags come last, after the recipe's, e.g. the shipped grid student's:
#   --grid-actions --grid-without-stop --grid-soft-temperature 0.05 --num-threads 1
set -euo pipefail
run=${1:-runs/fast}
seed=${2:-21}
shift $(( $# < 2 ? $# : 2 ))
cd "$(dirname "$0")/.."
sanav() { if [[ -x .venv/bin/sanav ]]; then .venv/bin/sanav "$@"; else command sanav "$@"; fi; }
args=(--run-dir "$run" --rounds 16 --seed "$seed" --steps-per-round 24000 --updates-per-round 2000
      --lr-schedule cosine --beta 1.0,0.5,0.3,0.2,0.1 --fov-aware-teacher --full-teacher-for-crossing
      --teacher-gap 0.2 --teacher-memory 2.0 --teacher-search --teacher-search-mode auto --ego-memory
      --target-memory --eval-episodes 40 --num-threads 2 "$@")
source scripts/distill_stage.sh
distill_stage "${args[@]}"
python3 -c 'import json, sys; print("wall-clock: %.0f min of training" % (json.load(open(sys.argv[1]))["wall_clock_s"] / 60))' \
  "$run/summary.json" | tee "$run/wall_clock.txt"
