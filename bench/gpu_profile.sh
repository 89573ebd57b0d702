#!/usr/bin/env bash
# One GPU sitting of diagnosis: per-op kernel and host profiles (bench/profile_ops.py) and ncu
# counters of the Warp kernels of the warp and CSPN ops. Results under $OUT.
set -uo pipefail
W=$(cat /tmp/wp/WHEEL_NAME)
[ -d /tmp/site/warp ] || { cat /tmp/wp/part0? > /tmp/$W && python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/$W; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/card.txt"
timeout ${PROFILE_S:-150} python3 bench/profile_ops.py --size ${SIZE:-8x192x256} --out "$OUT" 2>&1 | grep -v USDT > "$OUT/profile.log"
grep "^==\|  us  x" "$OUT/profile.log" | head -150
M=gpu__time_duration.sum,launch__registers_per_thread,launch__shared_mem_per_block_static,launch__shared_mem_per_block_dynamic,launch__occupancy_limit_registers,launch__occupancy_limit_shared_mem,sm__warps_active.avg.pct_of_peak_sustained_active,sm__throughput.avg.pct_of_peak_sustained_elapsed,dram__throughput.avg.pct_of_peak_sustained_elapsed,l1tex__throughput.avg.pct_of_peak_sustained_elapsed,launch__grid_size,launch__block_size,smsp__average_warp_latency_issue_stalled_barrier.pct,smsp__pcsamp_warps_issue_stalled_long_scoreboard
timeout ${NCU_S:-150} ncu --clock-control none --target-processes all -k "regex:${NCU_K:-cspn|bilinear}" --launch-count ${NCU_N:-40} \
  --metrics $M --csv --log-file "$OUT/ncu.csv" \
  python3 bench/profile_ops.py --only ${NCU_OPS:-cspn_propagate,bilinear_warp} --size ${SIZE:-8x192x256} --iters 2 --no-profile > "$OUT/ncu_run.log" 2>&1
python3 - "$OUT/ncu.csv" <<'PY'
import csv, sys, collections
rows = [r for r in csv.reader(l for l in open(sys.argv[1]) if l.startswith('"'))]
if not rows: print("no ncu rows"); sys.exit()
h = rows[0]; k = h.index("Kernel Name"); m = h.index("Metric Name"); v = h.index("Metric Value"); i = h.index("ID")
per = collections.OrderedDict()
for r in rows[1:]:
    per.setdefault((r[i], r[k][:60]), {})[r[m]] = r[v]
seen = set()
for (i_, name), d in per.items():
    if name in seen: continue
    seen.add(name)
    print(name, " | ".join(f"{a.split('__')[1][:38]}={b}" for a, b in d.items()))
PY
tail -3 "$OUT/ncu_run.log"
