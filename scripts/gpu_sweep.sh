#!/usr/bin/env bash
# A sweep of train.py configurations on one GPU (scripts/sweep.py), after the Warp wheel's parts are in
# place (README of the device tool: .wpx1 copied to /tmp/wp, .wpx2 carried with this call). Runs live
# in /tmp/sweep on the machine, so a second call with the same jobs file continues a cut-off sweep.
#   PRESETS="quick medium" bash scripts/gpu_sweep.sh JOBS_FILE [PARALLEL] [BUDGET_S]
set -uo pipefail
jobs=${1:?jobs file}; par=${2:-8}; budget=${3:-420}
[ -d /tmp/site/warp ] || { mkdir -p /tmp/site && cat /tmp/wp/part0 .wpx2/part1 | xz -dc | tar -x -C /tmp/site; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MOVINGINDOOR_CACHE=/tmp/mi_cache OMP_NUM_THREADS=2
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$OUT/card.txt" 2>/dev/null
cat "$OUT/card.txt"
for p in ${PRESETS:-quick}; do
  python3 -m data.synthetic --preset "$p" --seed 0 --out "/tmp/mi_cache/synthetic/${p}_seed0" --device cuda --no-progress | tail -1
done
python3 scripts/sweep.py --jobs "$jobs" --runs /tmp/sweep --parallel "$par" --budget-s "$budget" --out "$OUT"
tar czf "$OUT/logs.tgz" -C /tmp/sweep $(cd /tmp/sweep && ls *.log */metrics.jsonl */filter.json 2>/dev/null) 2>/dev/null
