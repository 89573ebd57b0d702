#!/usr/bin/env bash
# The GPU measurements, in calls of at most 10 minutes each (results under $OUT); each
# part's timeouts add up to less than that.
# On the lent machine, after the three .wpc transfers (see README):
#   bash bench/gpu_bench.sh a : the op tests on the GPU ($TESTS, default tests/kernels, incl. the
#        CUDA-graph capture tests, within $TESTS_S), per-op kernel/host profiles (bench/profile_ops.py),
#        ncu counters of every Warp kernel, and ncu's full sections and per-instruction stall
#        counters of the tiled CSPN kernels
#   bash bench/gpu_bench.sh b : bench_all (every op, three sizes, the training step eager and
#        graph-replayed; $BENCH_ARGS narrows it); MOVINGINDOOR_CSPN_{FWD,BWD}_BLOCKS pass through to it
#   bash bench/gpu_bench.sh c : for a short run (then part b with $BENCH_ARGS): the GPU tests of
#        $TESTS within $TESTS_S, the host time of eager op calls (bench_host.py), then part t
#        (NO_TILES=1 skips it)
#   bash bench/gpu_bench.sh t : the CSPN tile geometries compared (forward / backward pixels per
#        thread, $CSPN_SIZES), with SWEEP=1 also the launch-bounds settings (blocks per SM)
set -uo pipefail
W=$(cat /tmp/wp/WHEEL_NAME)
[ -d /tmp/site/warp ] || { cat /tmp/wp/part0? > /tmp/$W && python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/$W; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/card.txt"
# The tiled CSPN kernels' geometries (forward / backward pixels per thread: the default 4 / 2, and
# 2 / 2, 4 / 4, 2 / 4), graph-replayed, in one process.
cspn_tiles() {
  timeout ${CSPN_S:-150} python3 bench/bench_cspn.py --sizes ${CSPN_SIZES:-8x192x256,4x480x640} \
    --impls warp+graph --tiles --reps 40 2>&1 | grep -E "graph|rror" | tee -a "$OUT/cspn_tiles.log"
}
case ${1:?part: a | b | c | t} in
a)
  MOVINGINDOOR_TEST_DEVICE=cuda timeout ${TESTS_S:-200} python3 -m pytest -q -p no:cacheprovider ${TESTS:-tests/kernels} \
    2>&1 | tee "$OUT/gpu_tests.log" | tail -6
  timeout 60 python3 bench/profile_ops.py --size 8x192x256 --iters 30 --out "$OUT" 2>&1 | grep "^==" | tee "$OUT/profile.log"
  M=$(python3 -c "from bench.profile_ops import NCU_METRICS; print(NCU_METRICS)")
  timeout ${NCU_S:-110} ncu --clock-control none --target-processes all -k "regex:cuda_kernel_forward" --launch-count 80 \
    --metrics "$M" --csv --log-file "$OUT/ncu.csv" python3 bench/profile_ops.py --size 8x192x256 --iters 1 --no-profile \
    > "$OUT/ncu_run.log" 2>&1
  python3 bench/profile_ops.py --ncu-summary "$OUT/ncu.csv" | tee "$OUT/ncu_summary.txt"
  # Where the CSPN kernels stall: the full section set and the per-SASS-instruction source counters
  # of one tiled forward and one tiled backward launch, as text.
  timeout ${NCU_CSPN_S:-120} ncu --clock-control none --set full -k "regex:cspn_(fwd|bwd)_tiled" --launch-count 2 \
    -f -o /tmp/cspn_full python3 bench/profile_ops.py --size 8x192x256 --iters 1 --no-profile --only cspn_propagate \
    --impls warp > "$OUT/ncu_cspn_run.log" 2>&1
  if [ -f /tmp/cspn_full.ncu-rep ]; then
    ncu -i /tmp/cspn_full.ncu-rep --page details --print-details all > /tmp/cspn_details.txt 2>&1
    ncu -i /tmp/cspn_full.ncu-rep --page source --csv --print-source sass > /tmp/cspn_source.csv 2>&1
    tar czf "$OUT/ncu_cspn.tgz" -C /tmp cspn_details.txt cspn_source.csv
  fi
  ;;
b)
  # BENCH_ARGS: e.g. "--only ssim,losses,geometry,train_step --sizes 8x192x256,4x480x640"
  timeout ${BENCH_S:-570} python3 bench/bench_all.py --out "$OUT" --budget-s ${BUDGET_S:-500} ${BENCH_ARGS:-} 2>&1 \
    | tee "$OUT/bench.log" | tail -70
  ;;
c)
  MOVINGINDOOR_TEST_DEVICE=cuda timeout ${TESTS_S:-120} python3 -m pytest -q -p no:cacheprovider ${TESTS:-tests/kernels} \
    2>&1 | tee "$OUT/gpu_tests.log" | tail -6
  timeout 60 python3 bench/bench_host.py --device cuda --out "$OUT" 2>&1 | tail -12 | tee "$OUT/host.log"
  [ -n "${NO_TILES:-}" ] || cspn_tiles
  ;;
t)
  cspn_tiles
  if [ -n "${SWEEP:-}" ]; then  # the launch bounds (blocks per SM the compiler must fit), default tiles
    for fb in 2:1 2:2 3:1; do
      MOVINGINDOOR_CSPN_FWD_BLOCKS=${fb%:*} MOVINGINDOOR_CSPN_BWD_BLOCKS=${fb#*:} timeout 60 \
        python3 bench/bench_cspn.py --sizes 8x192x256 --impls warp+graph --reps 40 2>&1 \
        | grep -E "graph|rror" | sed "s/^/[fwd ${fb%:*} bwd ${fb#*:} blocks\/SM] /" | tee -a "$OUT/cspn_blocks.log"
    done
  fi
  ;;
esac
