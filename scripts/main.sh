#!/usr/bin/env bash
# The main job on the embedded default: generate the `quick` synthetic set, train SF-Net (stage 1),
# filter pure rotations (stage 2), train DepthNet + PoseNet (stage 3), evaluate, print the metrics.
# Re-running continues an interrupted run. Extra arguments go to train.py (e.g. --set ops=torch).
source "$(dirname "$0")/env.sh"
# One torch thread: on 2 cores the Warp CPU kernels and torch's own threads otherwise contend
# (measured: 1.3 vs 0.7 training steps/s).
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
out="${RUN_DIR:-runs/quick}"
resume=()
[ -f "$out/config.yaml" ] && resume=(--resume)
python train.py --config configs/quick.yaml --out "$out" "${resume[@]}" "$@"
