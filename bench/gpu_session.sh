#!/usr/bin/env bash
# One GPU sitting: install the carried Warp wheel, run the op tests on the GPU, then all benchmarks.
# Usage on the lent machine (after the three .wpc transfers): bash bench/gpu_session.sh [tests|bench|all]
set -uo pipefail
W=$(cat /tmp/wp/WHEEL_NAME)
[ -d /tmp/site/warp ] || { cat /tmp/wp/part0? > /tmp/$W && python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/$W; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
what=${1:-all}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/card.txt"
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)" | tee -a "$OUT/card.txt"
if [ "$what" = tests ] || [ "$what" = all ]; then
  MOVINGINDOOR_TEST_DEVICE=cuda timeout 280 python3 -m pytest -q -x -p no:cacheprovider tests/kernels tests/test_training_losses.py \
    2>&1 | tee "$OUT/gpu_tests.log" | tail -25
fi
if [ "$what" = bench ] || [ "$what" = all ]; then
  timeout 540 python3 bench/bench_all.py --out "$OUT" --budget-s 480 2>&1 | tee "$OUT/bench.log" | tail -80
fi
