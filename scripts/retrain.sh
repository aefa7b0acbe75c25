#!/usr/bin/env bash
# Retrains the built-in model from scratch with the shipped model card's recipe: one command for
# what the card lists as several `avery train` invocations (a from-scratch run, then `--from` runs
# each starting from the weights the one before wrote). Each invocation resumes its own run
# folder, so rerunning this script after an interruption goes on where it stopped.
#
# usage: scripts/retrain.sh [--print] [RUNS_DIR]
#   --print   print the commands, one per line, and run none
#   RUNS_DIR  where the run folders go (default: the card's, /root/avery-runs); the final weights
#             are the last folder's avery-tiny.safetensors, scored on the card's slice at the end
#             of each run (`train-report.json`).
set -euo pipefail
cd "$(dirname "$0")/.."
card=model/weights/avery-tiny.card.json
print_only=
if [ "${1:-}" = --print ]; then
    print_only=1
    shift
fi
runs="${1:-}"
mapfile -t commands < <(python3 - "$card" "$runs" <<'PY'
import json, sys
card, runs = sys.argv[1], sys.argv[2]
chain = json.load(open(card))["command"].split(" && ")
card_runs = "/root/avery-runs"
for command in chain:
    words = command.split()
    # The card's folders are absolute paths under /root/avery-runs; move them all together, so
    # each `--from` still names the weights of the run before it.
    if runs:
        words = [runs.rstrip("/") + w[len(card_runs):] if w.startswith(card_runs + "/") else w for w in words]
    print(" ".join(words))
PY
)
if [ -n "$print_only" ]; then
    printf '%s\n' "${commands[@]}"
    exit 0
fi
echo "retraining with ${#commands[@]} command(s) from $card" >&2
for i in "${!commands[@]}"; do
    echo "[$((i + 1))/${#commands[@]}] ${commands[$i]}" >&2
    bash -c "${commands[$i]}"
done
