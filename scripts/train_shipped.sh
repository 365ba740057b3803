#!/usr/bin/env bash
# Train the shipped policy from scratch on this machine (the README's reproduction command) and report the
# wall-clock: stage 1 distils the full-information teacher into the depth student (DAgger, 14 rounds);
# stage 2 goes on with the FOV-aware teacher (it plans only around obstacles the camera saw lately, where
# they stand, and keeps the way it turns), whose labels the student can explain from what it sees.
# Usage: scripts/train_shipped.sh [RUN_ROOT]    then: sanav eval-all --policy RUN_ROOT/stage2/best_policy.pt
set -euo pipefail
root=${1:-runs/shipped}
cd "$(dirname "$0")/.."
sanav() { if [[ -x .venv/bin/sanav ]]; then .venv/bin/sanav "$@"; else command sanav "$@"; fi; }
start=$(date +%s)
sanav distill --run-dir "$root/stage1" --rounds 14 --steps-per-round 10000 --updates-per-round 1500 --hours 1.25
sanav distill --run-dir "$root/stage2" --rounds 60 --hours 1.6 --fov-aware-teacher --seed 2 \
  --init-from "$root/stage1/policy.pt" --beta 0.3,0.2,0.1
echo "wall-clock: $(( ($(date +%s) - start) / 60 )) min on $(nproc) cores" | tee "$root/wall_clock.txt"
