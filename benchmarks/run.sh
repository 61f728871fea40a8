#!/usr/bin/env bash
# Run every benchmark; pass --quick for the CI smoke mode. JSON lines go to
# benchmarks/results/<script>.jsonl (results/quick/ with --quick), the tables to stderr and
# <script>.txt next to them.
set -euo pipefail
cd "$(dirname "$0")"
out=results
[[ " $* " == *" --quick "* ]] && out=results/quick
mkdir -p "$out"
for script in latency throughput single_lane work_precision gradient step_cost stiffness observer_step dot_lowering; do
    rm -f "$out/$script.jsonl"
    python "$script.py" --jsonl "$out/$script.jsonl" "$@" 2> >(tee "$out/$script.txt" >&2)
done
