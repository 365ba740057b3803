#!/usr/bin/env bash
# Train the three learned rows of the ablation table for the same wall-clock budget, one after the other,
# then evaluate each best policy (and the scripted baseline) on the same episodes.
# Usage: scripts/ablation.sh HOURS [EPISODES]    (resumes a run folder that already exists)
set -euo pipefail
hours=${1:?usage: scripts/ablation.sh HOURS [EPISODES]}
episodes=${2:-200}
cd "$(dirname "$0")/.."
sanav() { if [[ -x .venv/bin/sanav ]]; then .venv/bin/sanav "$@"; else command sanav "$@"; fi; }
for algo in san-td3 td3 dqn-san; do
  run="runs/ablation_${algo}"
  resume=()
  [[ -f "$run/checkpoint.pt" ]] && resume=(--resume)
  sanav train --config configs/ablation.toml --algo "$algo" --run-dir "$run" --hours "$hours" "${resume[@]}"
done
for algo in san-td3 td3 dqn-san scripted; do
  policy="runs/ablation_${algo}/best_policy.pt"
  [[ $algo == scripted ]] && policy=scripted
  sanav eval-all --policy "$policy" --episodes "$episodes" --seed 0 --workers 1 \
    --scenario dynamic8 --scenario dynamic12 --out "docs/results/ablation/${algo}"
done
