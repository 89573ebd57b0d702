#!/usr/bin/env bash
# The measuring of one GPU sitting, in two calls of at most 10 minutes each (results under $OUT):
#   part a : the op tests on the GPU (incl. CUDA-graph capture), the CSPN launch-bounds settings
#            compared (bench_cspn, Warp variants only), per-op kernel/host profiles
#   part b : bench_all (every op, three sizes, the training step eager and graph-replayed), with the
#            CSPN setting part a found fastest
set -uo pipefail
W=$(cat /tmp/wp/WHEEL_NAME)
[ -d /tmp/site/warp ] || { cat /tmp/wp/part0? > /tmp/$W && python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/$W; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/card.txt"
case ${1:?part: a | b} in
a)
  MOVINGINDOOR_TEST_DEVICE=cuda timeout ${TESTS_S:-170} python3 -m pytest -q -p no:cacheprovider \
    tests/kernels/test_compile.py tests/kernels/test_cspn.py tests/kernels/test_losses.py tests/kernels/test_dispatch.py \
    2>&1 | tee "$OUT/gpu_tests.log" | tail -6
  for fb in 2:1 2:2 3:1; do
    MOVINGINDOOR_CSPN_FWD_BLOCKS=${fb%:*} MOVINGINDOOR_CSPN_BWD_BLOCKS=${fb#*:} timeout 60 \
      python3 bench/bench_cspn.py --sizes 8x192x256 --impls warp+graph --reps 40 2>&1 \
      | grep -E "graph|rror" | sed "s/^/[fwd ${fb%:*} bwd ${fb#*:} blocks\/SM] /" | tee -a "$OUT/cspn_blocks.log"
  done
  timeout 60 python3 bench/profile_ops.py --size 8x192x256 --iters 30 --out "$OUT" 2>&1 | grep "^==" | tee "$OUT/profile.log"
  ;;
b)
  timeout 570 python3 bench/bench_all.py --out "$OUT" --budget-s ${BUDGET_S:-500} 2>&1 | tee "$OUT/bench.log" | tail -70
  ;;
esac
