#!/usr/bin/env bash
# The medium ablation (scripts/sweeps/gpu_medium.txt) and the real-video seeds (real_video_seeds.txt) side by
# side on one GPU. Needs the Warp parts (scripts/gpu_sweep.sh) and, for the real runs, a copy of
# ../shared/data in .realdata/. A medium sweep that an earlier call started (MEDIUM_ONLY=1: start it in
# the background and return) is waited for, not started again; a call with the same command resumes what was
# cut off. The tables: $OUT/medium/sweep.md, $OUT/real/real/sweep.md.
#   DEADLINE=570 bash scripts/gpu_medium_real.sh
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT/medium" "$OUT/real"
DEADLINE=${DEADLINE:-570}
[ -d /tmp/site/warp ] || { mkdir -p /tmp/site && cat /tmp/wp/part0 .wpx2/part1 | xz -dc | tar -x -C /tmp/site; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MOVINGINDOOR_CACHE=/tmp/mi_cache OMP_NUM_THREADS=2
medium="scripts/sweeps/gpu_medium.txt"
if ! pgrep -f "sweep.py --jobs $medium" > /dev/null; then
  OUT=/tmp/medium_out PRESETS=medium DEADLINE=$DEADLINE setsid nohup bash scripts/gpu_sweep.sh "$medium" \
      "${PAR_MEDIUM:-14}" $(( DEADLINE - 150 )) > /tmp/medium.log 2>&1 < /dev/null &
fi
[ -n "${MEDIUM_ONLY:-}" ] && { sleep 20; tail -n 5 /tmp/medium.log; exit 0; }
OUT="$OUT/real" DEADLINE=$(( DEADLINE - 20 )) FRAMES=0 JOBS=scripts/sweeps/real_video_seeds.txt \
    PARALLEL=${PAR_REAL:-9} bash scripts/gpu_real.sh > "$OUT/real.log" 2>&1
while pgrep -f "sweep.py --jobs $medium" > /dev/null && [ "$SECONDS" -lt "$DEADLINE" ]; do sleep 5; done
python3 scripts/sweep.py --jobs "$medium" --runs /tmp/sweep --budget-s 0.001 --out "$OUT/medium" > /dev/null 2>&1
cp /tmp/medium.log /tmp/medium_out/card.txt "$OUT/medium/" 2>/dev/null
tar czf "$OUT/medium/logs.tgz" -C /tmp/sweep $(cd /tmp/sweep && ls *.log */metrics.jsonl 2>/dev/null) 2>/dev/null
cat "$OUT/medium/sweep.md" "$OUT/real/real/sweep.md" 2>/dev/null
