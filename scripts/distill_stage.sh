# Sourced by the training scripts. `distill_stage ARGS...` runs `sanav distill ARGS` unless the run in its
# --run-dir finished (its summary.json does not say it was interrupted), and with --resume when the run
# stopped after a whole round (distill_checkpoint.pt), so the same script continues after a kill or in a
# later session. Needs a `sanav` function or command.
distill_stage() {
  local dir="" prev="" arg
  for arg in "$@"; do [[ $prev == --run-dir ]] && dir=$arg; prev=$arg; done
  if [[ -z $dir ]]; then echo "distill_stage: no --run-dir" >&2; return 2; fi
  if [[ -f $dir/summary.json ]] && ! grep -q '"stopped_by": "interrupted"' "$dir/summary.json"; then
    echo "$dir: done, skipped"
  elif [[ -f $dir/distill_checkpoint.pt ]]; then
    sanav distill "$@" --resume
  else
    sanav distill "$@"
  fi
}
