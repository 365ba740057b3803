#!/usr/bin/env bash
# Three soft-target grid students (scripts/train_fast.sh's recipe with the shipped flags, seeds 42-44) joined
# into one policy that acts on their mean command scores (sanav ensemble, policy/ensemble.py). Two seeds train
# side by side with one torch thread each (2 cores), then the third; each run resumes where it stopped, so the
# same command continues after a kill or in a later session. Prints each run's own training clock and the sum.
# Usage: scripts/train_ensemble.sh [RUN_ROOT] [OUT]    then: sanav eval-all --policy OUT
set -euo pipefail
root=${1:-runs}
out=${2:-$root/ensemble.pt}
cd "$(dirname "$0")/.."
sanav() { if [[ -x .venv/bin/sanav ]]; then .venv/bin/sanav "$@"; else command sanav "$@"; fi; }
mkdir -p "$root"
flags=(--grid-actions --grid-without-stop --grid-soft-temperature 0.05 --num-threads 1)
scripts/train_fast.sh "$root/soft_s42" 42 "${flags[@]}" > "$root/soft_s42.log" 2>&1 &
first=$!
scripts/train_fast.sh "$root/soft_s43" 43 "${flags[@]}" > "$root/soft_s43.log" 2>&1
wait "$first"
scripts/train_fast.sh "$root/soft_s44" 44 "${flags[@]}" > "$root/soft_s44.log" 2>&1
sanav ensemble "$root/soft_s42/policy.pt" "$root/soft_s43/policy.pt" "$root/soft_s44/policy.pt" --out "$out"
python3 - "$root" <<'PY'
import json, sys
clocks = [json.load(open(f"{sys.argv[1]}/soft_s{seed}/summary.json"))["wall_clock_s"] / 60 for seed in (42, 43, 44)]
print("training clocks: " + ", ".join(f"seed {s} {c:.0f} min" for s, c in zip((42, 43, 44), clocks))
      + f"; sum {sum(clocks):.0f} min")
PY
