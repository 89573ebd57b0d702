#!/usr/bin/env bash
# The real-video runs (scripts/sweeps/real_video.txt) on one GPU, then README's "Your own video" worked
# example: the TUM sample exported as a plain folder, trained through configs/video.yaml with the TUM
# config's split, and eval.py predict's contact sheet. Needs a copy of ../shared/data in .realdata/ and
# the Warp parts in place (scripts/gpu_sweep.sh).
#   DEADLINE=540 [JOBS=scripts/sweeps/real_video.txt] [FRAMES=0] bash scripts/gpu_real.sh
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MOVINGINDOOR_CACHE=/tmp/mi_cache OMP_NUM_THREADS=2
[ "${FRAMES:-1}" = 0 ] || ( python3 -m data.export_frames --dataset tum --root .realdata/tum_fr1_xyz --out /tmp/tum_frames > "$OUT/tum_frames.log" 2>&1 &&
  python3 train.py --config configs/video.yaml --set data.root=/tmp/tum_frames --set data.val_fraction=0.3 \
      --out /tmp/runs/tum_frames >> "$OUT/tum_frames.log" 2>&1 &&
  python3 eval.py predict --checkpoint /tmp/runs/tum_frames/stage3.pt --input /tmp/tum_frames --out /tmp/tum_depth \
      >> "$OUT/tum_frames.log" 2>&1 &&
  cp /tmp/tum_depth/contact_sheet.png /tmp/runs/tum_frames/metrics.json "$OUT/" ) &
mkdir -p "$OUT/real"
timeout "${DEADLINE:-540}" python3 scripts/sweep.py --jobs "${JOBS:-scripts/sweeps/real_video.txt}" --runs /tmp/real \
    --parallel "${PARALLEL:-10}" --budget-s "$(( ${DEADLINE:-540} - 120 ))" --out "$OUT/real"
wait
tail -n 3 "$OUT/tum_frames.log" 2>/dev/null
