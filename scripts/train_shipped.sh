#!/usr/bin/env bash
# Train the shipped policy from scratch on this machine (the README's reproduction command) and report the
# wall-clock. Eight distillation stages (DAgger), each continuing the last:
#   1. the full-information teacher (14 rounds);
#   2. the FOV-aware teacher: it plans only around obstacles the camera saw lately, where they stand, and
#      keeps the way it turns, so the student can explain its labels from what it sees (5 rounds);
#   3. + the egocentric memory of the last 1.5 s of depth (7 rounds);
#   4. + the target memory, where the target was last seen (7 rounds);
#   5. + a teacher that searches as the student must until the robot has found the target (3 rounds);
#   6. the search moves (drives to the target memory's waypoint in rooms, spins first in small arenas), with
#      a wider gap and a longer obstacle memory for the teacher, the full teacher where obstacles cross (7 rounds);
#   7. twice the rollout steps per round (11 rounds);
#   8. a cosine learning rate in each round, 2000 updates a round (6 rounds).
# The shipped checkpoint is stage 8's last round. Rounds, not hours, bound every stage, so the
# recipe is the one that made the shipped checkpoint whatever the machine's speed.
# Usage: scripts/train_shipped.sh [RUN_ROOT]    then: sanav eval-all --policy RUN_ROOT/stage8/policy.pt
set -euo pipefail
root=${1:-runs/shipped}
cd "$(dirname "$0")/.."
sanav() { if [[ -x .venv/bin/sanav ]]; then .venv/bin/sanav "$@"; else command sanav "$@"; fi; }
# A stage that finished is skipped and one that was stopped resumes from its last whole round, so the same
# command continues the recipe after a kill or in a later session.
source scripts/distill_stage.sh
start=$(date +%s)
common=(--beta 0.3,0.2,0.1 --fov-aware-teacher)
distill_stage --run-dir "$root/stage1" --rounds 14 --steps-per-round 10000 --updates-per-round 1500
distill_stage --run-dir "$root/stage2" --rounds 5 --seed 2 --init-from "$root/stage1/policy.pt" "${common[@]}"
distill_stage --run-dir "$root/stage3" --rounds 7 --seed 4 --init-from "$root/stage2/policy.pt" "${common[@]}" \
  --ego-memory --eval-episodes 40
distill_stage --run-dir "$root/stage4" --rounds 7 --seed 8 --init-from "$root/stage3/policy.pt" "${common[@]}" \
  --ego-memory --target-memory --eval-episodes 40
distill_stage --run-dir "$root/stage5" --rounds 3 --seed 9 --init-from "$root/stage4/policy.pt" "${common[@]}" \
  --ego-memory --target-memory --teacher-search --eval-episodes 40
distill_stage --run-dir "$root/stage6" --rounds 7 --seed 11 --init-from "$root/stage5/policy.pt" "${common[@]}" \
  --ego-memory --target-memory --teacher-search --teacher-search-mode auto --full-teacher-for-crossing \
  --teacher-gap 0.2 --teacher-memory 2.0 --eval-episodes 40
late=(--beta 0.2,0.1 --fov-aware-teacher --ego-memory --target-memory --teacher-search --teacher-search-mode auto
      --full-teacher-for-crossing --teacher-gap 0.2 --teacher-memory 2.0 --eval-episodes 40 --steps-per-round 24000)
distill_stage --run-dir "$root/stage7" --rounds 11 --seed 13 --init-from "$root/stage6/policy.pt" "${late[@]}"
distill_stage --run-dir "$root/stage8" --rounds 6 --seed 14 --init-from "$root/stage7/policy.pt" "${late[@]}" \
  --updates-per-round 2000 --lr-schedule cosine
# Training wall-clock summed over the stages' own clocks, which a resumed stage carries on.
total=$(python3 -c 'import json, sys; print(round(sum(json.load(open(f))["wall_clock_s"] for f in sys.argv[1:]) / 60))' \
  "$root"/stage*/summary.json)
echo "wall-clock: $total min of training on $(nproc) cores ($(( ($(date +%s) - start) / 60 )) min this call)" \
  | tee "$root/wall_clock.txt"
