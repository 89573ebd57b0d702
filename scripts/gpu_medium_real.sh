#!/usr/bin/env bash
# The medium ablation (scripts/sweeps/gpu_medium.txt) and the real-video seeds (real_video_seeds.txt) side by
# side on one GPU, in one call; a second call with the same command resumes what was cut off. Needs the Warp
# parts (scripts/gpu_sweep.sh) and a copy of ../shared/data in .realdata/.
#   DEADLINE=570 bash scripts/gpu_medium_real.sh
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT/medium" "$OUT/real"
DEADLINE=${DEADLINE:-570}
[ -d /tmp/site/warp ] || { mkdir -p /tmp/site && cat /tmp/wp/part0 .wpx2/part1 | xz -dc | tar -x -C /tmp/site; }
OUT="$OUT/medium" PRESETS=medium DEADLINE=$DEADLINE bash scripts/gpu_sweep.sh scripts/sweeps/gpu_medium.txt \
    "${PAR_MEDIUM:-14}" $(( DEADLINE - 150 )) > "$OUT/medium.log" 2>&1 &
OUT="$OUT/real" DEADLINE=$(( DEADLINE - 20 )) FRAMES=0 JOBS=scripts/sweeps/real_video_seeds.txt \
    PARALLEL=${PAR_REAL:-9} bash scripts/gpu_real.sh > "$OUT/real.log" 2>&1
wait
tail -n 25 "$OUT/medium/sweep.md" "$OUT/real/real/sweep.md" 2>/dev/null
