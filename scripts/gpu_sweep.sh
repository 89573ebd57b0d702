#!/usr/bin/env bash
# A sweep of train.py configurations on one GPU (scripts/sweep.py). Warp comes from the wheel's two
# parts, /tmp/wp/part0 on the machine and .wpx2/part1 beside the project, unpacked into /tmp/site. Runs live
# in /tmp/sweep on the machine, so a second call with the same jobs file continues a cut-off sweep. Each
# shared SF-Net comes back as $OUT/NAME.tar (over 15 MiB as NAME.tar.00, .01, ...: medium's is 30 MiB) as soon
# as it is trained; copied into .sfnets/ here and carried, it spares a fresh machine its training. .sfnets and
# .wpx2 together are over a call's 64 MiB: carry .sfnets alone first (`mkdir -p /tmp/sfnets && cp .sfnets/*
# /tmp/sfnets/`), then run with SFNETS=/tmp/sfnets.
#   PRESETS="quick medium" [ROOMS24=1] [CEILING=VARIANTS_FILE] [ONLY=NAME,NAME] [SFNETS=DIR] bash scripts/gpu_sweep.sh JOBS_FILE [PARALLEL] [BUDGET_S]
set -uo pipefail
SECONDS=0
jobs=${1:?jobs file}; par=${2:-8}; budget=${3:-420}
[ -d /tmp/site/warp ] || { mkdir -p /tmp/site && cat /tmp/wp/part0 .wpx2/part1 | xz -dc | tar -x -C /tmp/site; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MOVINGINDOOR_CACHE=/tmp/mi_cache OMP_NUM_THREADS=2
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$OUT/card.txt" 2>/dev/null
cat "$OUT/card.txt"
for p in ${PRESETS:-quick}; do
  python3 -m data.synthetic --preset "$p" --seed 0 --out "/tmp/mi_cache/synthetic/${p}_seed0" --device cuda --no-progress | tail -1
done
if [ -n "${ROOMS24:-}" ] && [ ! -f /tmp/rooms24/meta.json ]; then  # the 24-room variant of quick (same frame count)
  python3 -c "from data import synthetic as s; s.PRESETS['rooms24'] = s.Preset(96, 128, 24, 20, 4); s.generate('rooms24', 0, '/tmp/rooms24', device='cuda', progress=False)"
fi
if [ -n "${CEILING:-}" ]; then  # DepthNet's supervised ceiling (scripts/depth_ceiling.py) beside the sweep
  timeout $(( ${DEADLINE:-550} - 20 )) python3 scripts/depth_ceiling.py --variants "$CEILING" --parallel 4 --out "$OUT" \
    > "$OUT/depth_ceiling.log" 2>&1 &
fi
# DEADLINE: seconds from this script's start after which the sweep stops (its runs are killed with the call;
# the next call with the same jobs file resumes them from their checkpoints). Leave the call ~30 s beyond it.
sfnets=${SFNETS:-.sfnets}; imports=(); [ -d "$sfnets" ] && imports=(--import "$sfnets")
left=$(( ${DEADLINE:-550} - SECONDS )); [ "$left" -gt 0 ] || left=1  # timeout 0 would mean none
timeout "$left" python3 scripts/sweep.py --jobs "$jobs" --runs /tmp/sweep --parallel "$par" --budget-s "$budget" --out "$OUT" ${ONLY:+--only "$ONLY"} "${imports[@]}"
wait
tail -n 20 "$OUT/depth_ceiling.log" 2>/dev/null
tar czf "$OUT/logs.tgz" -C /tmp/sweep $(cd /tmp/sweep && ls *.log */metrics.jsonl */metrics.json */filter.json */*_profile.txt 2>/dev/null) 2>/dev/null  # metrics.json: a run scored after the last table
