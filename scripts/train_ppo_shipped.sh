#!/usr/bin/env bash
# The shipped policy from scratch in one command: the soft-target grid student (scripts/train_fast.sh with the
# grid flags, about 81 min on 2 cores), then PPO on the task's reward from it for 480 iterations, 1.47 M
# environment steps (sanav finetune, about 83 min with two worker processes). Each part resumes where it
# stopped, so the same command continues after a kill or in a later session. Prints both clocks and the sum.
# Usage: scripts/train_ppo_shipped.sh [RUN_ROOT] [SEED] [PPO_SEED]
#   then: sanav eval-all --policy RUN_ROOT/ppo/policy.pt
set -euo pipefail
root=${1:-runs/ppo_shipped}
seed=${2:-42}
ppo_seed=${3:-3}
cd "$(dirname "$0")/.."
sanav() { if [[ -x .venv/bin/sanav ]]; then .venv/bin/sanav "$@"; else command sanav "$@"; fi; }
mkdir -p "$root"
scripts/train_fast.sh "$root/grid" "$seed" --grid-actions --grid-without-stop --grid-soft-temperature 0.05 \
  --num-threads 1
ppo=(--init-from "$root/grid/policy.pt" --run-dir "$root/ppo" --seed "$ppo_seed" --lr 5e-5 --iterations 480)
if [[ -f "$root/ppo/ppo_checkpoint.pt" ]]; then ppo+=(--resume); fi
sanav finetune "${ppo[@]}"
python3 - "$root" <<'PY' | tee "$root/wall_clock.txt"
import json, sys
grid = json.load(open(f"{sys.argv[1]}/grid/summary.json"))["wall_clock_s"] / 60
ppo = json.load(open(f"{sys.argv[1]}/ppo/summary.json"))["wall_clock_s"] / 60
print(f"wall-clock: grid student {grid:.0f} min + PPO {ppo:.0f} min = {grid + ppo:.0f} min of training")
PY
