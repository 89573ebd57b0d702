#!/usr/bin/env bash
# The paper's ablation (Table 2) and flow comparison (Table 4) on the GPU, on the `medium` synthetic set
# (192x256), sized for a few minutes of one GPU. Runs live in /tmp/ablation on the machine between calls.
#   phase sfnet : render the set, match seeds, train the two SF-Nets (with / without propagation) + filter
#   phase depth : the six Table-2 rows' stage 3 (concurrently, sharing the SF-Nets), then evaluation
#   phase figs  : pictures and the summary into $OUT
# Environment: STEPS1, STEPS3 (training steps), OUT (results folder), EXTRA (more train.py arguments
# for every run, e.g. EXTRA="--set depth.normalize=mean --set depth.center_logits=false": the
# DepthNet of the runs before 4ab33b1), VARIANT ("tag|more train.py arguments": rows 5 and 6 once
# more with those arguments, as runs 5_..._tag and 6_..._tag, sharing the SF-Net).
set -uo pipefail
phase=${1:?phase: sfnet | depth | figs | all}
if [ "$phase" = all ]; then
  for p in sfnet depth figs; do bash "$0" $p; done
  exit 0
fi
W=$(cat /tmp/wp/WHEEL_NAME)
[ -d /tmp/site/warp ] || { cat /tmp/wp/part0? > /tmp/$W && python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/$W; }
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MOVINGINDOOR_CACHE=/tmp/mi_cache OMP_NUM_THREADS=2
OUT=${OUT:-/tmp/out}; R=/tmp/ablation; mkdir -p "$OUT" "$R"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$OUT/card.txt" 2>/dev/null
S1=${STEPS1:-1500}; S3=${STEPS3:-2000}
common=(--config configs/full.yaml --set data.preset=medium --set data.num_workers=8 --set eval.max_images=200 ${EXTRA:-})
rows="1_rgb_rposenet_nofilter 2_rgb_rposenet_filter 3_noprop_fposenet_nofilter 4_noprop_fposenet_filter 5_prop_rposenet_filter 6_prop_fposenet_filter"
V=${VARIANT:-}; tag=${V%%|*}; vargs=(${V#*|}); variants=${V:+"5_prop_rposenet_filter_$tag 6_prop_fposenet_filter_$tag"}
case $phase in
sfnet)
  python3 -m data.synthetic --preset medium --seed 0 --out /tmp/mi_cache/synthetic/medium_seed0 --device cuda 2>&1 | tail -2
  for v in prop noprop; do
    row=$([ $v = prop ] && echo 6_prop_fposenet_filter || echo 4_noprop_fposenet_filter)
    python3 train.py "${common[@]}" --config configs/ablation/$row.yaml --out $R/sfnet_$v --no-eval \
      --set stage1.steps=$S1 --set stage3.steps=0 --set name=sfnet_$v > $R/sfnet_$v.log 2>&1 &
  done
  wait; tail -n 3 $R/sfnet_*.log; grep -h dropped $R/sfnet_*.log
  ;;
depth)
  for row in $rows $variants; do
    mkdir -p $R/$row
    case $row in
      2_*|5_*|6_*) cp $R/sfnet_prop/stage1.pt $R/sfnet_prop/filter.json $R/$row/ ;;
      4_*) cp $R/sfnet_noprop/stage1.pt $R/sfnet_noprop/filter.json $R/$row/ ;;
      3_*) cp $R/sfnet_noprop/stage1.pt $R/$row/ ;;
    esac
    extra=(); cfg=$row
    if [ -n "$variants" ] && [ "${row%_$tag}" != "$row" ]; then extra=("${vargs[@]}"); cfg=${row%_$tag}; fi
    python3 train.py "${common[@]}" --config configs/ablation/$cfg.yaml --out $R/$row \
      --set stage1.steps=$S1 --set stage3.steps=$S3 --set name=$row "${extra[@]}" > $R/$row.log 2>&1 &
  done
  wait
  for row in $rows $variants; do echo "== $row"; tail -n 12 $R/$row.log | grep -v "it/s"; done
  ;;
figs)
  python3 scripts/figures.py --baseline $R/1_rgb_rposenet_nofilter --ours $R/6_prop_fposenet_filter \
    --noprop $R/4_noprop_fposenet_filter --runs $(for r in $rows $variants; do echo $R/$r; done) --out "$OUT" 2>&1 | tail -3
  ;;
esac
# One file for all rows' metrics (a call brings back at most 8 files).
python3 -c "import json, pathlib, sys; r = pathlib.Path(sys.argv[1]); json.dump({d.name: json.loads((d / 'metrics.json').read_text()) for d in sorted(r.iterdir()) if (d / 'metrics.json').is_file()}, open(sys.argv[2], 'w'), indent=1)" $R "$OUT/metrics_all.json"
tar czf "$OUT/logs.tgz" -C $R $(cd $R && ls -d *.log */metrics.jsonl */filter.json */config.yaml 2>/dev/null | grep -v "outlier") 2>/dev/null
ls -la "$OUT"
