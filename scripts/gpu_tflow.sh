#!/usr/bin/env bash
# One GPU call: scripts/sweeps/gpu_medium_tflow.txt, then scripts/translation_given_rotation.py on its finished runs.
#   DEADLINE=520 bash scripts/gpu_tflow.sh
PRESETS=medium bash scripts/gpu_sweep.sh scripts/sweeps/gpu_medium_tflow.txt 10 300
export PYTHONPATH=/tmp/site:$PWD MOVINGINDOOR_CACHE=/tmp/mi_cache
OUT=${OUT:-/tmp/out}
done_runs=$(for r in /tmp/sweep/row6_s* /tmp/sweep/tflow_s* /tmp/sweep/pscale_s* /tmp/sweep/prp_s*; do [ -f "$r/metrics.json" ] && echo "$r"; done)
[ -n "$done_runs" ] && timeout 60 python3 scripts/translation_given_rotation.py $done_runs > "$OUT/translation_given_rotation.txt" 2>&1
tail -n 30 "$OUT/translation_given_rotation.txt" 2>/dev/null
