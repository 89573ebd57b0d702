#!/usr/bin/env bash
# The depth-collapse diagnostic of RESULTS.md section 0, on the CPU (2 cores, about 45 minutes): the
# full method (row 6) and the perfect-teacher diagnostic on the `quick` set, 600 DepthNet/PoseNet
# steps, seeds 0-2, with DepthNet's old scale handling (depth.normalize=mean, free logits) and the
# current default (mean_disp, centred logits). The row-6 runs share one SF-Net and filter (trained
# once, 400 steps), so they differ in DepthNet/PoseNet only. Every run logs train/disp_low and
# train/disp_high (the shares of sigmoid disparities at the far / near end) and is evaluated.
# VARIANTS picks the settings (default "old new"; "fs50": the current default with F-PoseNet's flow
# input scaled by 50, RESULTS.md section 0b). A run whose metrics.json exists is not run again.
#   bash scripts/collapse_diagnostic.sh       # runs under ${R:-/tmp/collapse}; the table on stdout
#   VARIANTS=fs50 bash scripts/collapse_diagnostic.sh
source "$(dirname "$0")/env.sh"
R=${R:-/tmp/collapse}; SEEDS=${SEEDS:-0 1 2}; VARIANTS=${VARIANTS:-old new}; mkdir -p "$R"
export OMP_NUM_THREADS=1 R
declare -A scale=([old]="--set depth.normalize=mean --set depth.center_logits=false --set pose.flow_scale=1"
                  [new]="--set depth.normalize=mean_disp --set depth.center_logits=true --set pose.flow_scale=1"
                  [fs50]="--set depth.normalize=mean_disp --set depth.center_logits=true --set pose.flow_scale=50")
{
  [ -f "$R/sfnet/.done" ] || echo "sfnet --config configs/ablation/6_prop_fposenet_filter.yaml --set stage3.steps=0 --no-eval"
  for s in $SEEDS; do for v in $VARIANTS; do
    echo "oracle_${v}_s$s --config configs/diagnostic/oracle_gtflow_fposenet.yaml --set stage1.steps=0 --set seed=$s ${scale[$v]}"
  done; done
  for s in $SEEDS; do for v in $VARIANTS; do
    echo "row6_${v}_s$s --config configs/ablation/6_prop_fposenet_filter.yaml --set seed=$s ${scale[$v]}"
  done; done
} > "$R/jobs.txt"
python -m data.synthetic --preset quick --seed 0 --no-progress \
  --out "${MOVINGINDOOR_CACHE:-$HOME/.cache/movingindoor}/synthetic/quick_seed0"  # once, before the runs
# Two runs at a time; a row-6 run first waits for the shared SF-Net and filter, then copies them.
xargs -P 2 -L 1 bash -c '
  name=$0
  [ -f "$R/$name/metrics.json" ] && { echo "done before: $name"; exit 0; }
  if [ "${name#row6}" != "$name" ]; then
    while [ ! -f "$R/sfnet/.done" ]; do sleep 10; done
    [ -f "$R/sfnet/filter.json" ] || { echo "$name skipped: no SF-Net (see $R/sfnet.log)"; exit 0; }
    mkdir -p "$R/$name"; cp "$R/sfnet/stage1.pt" "$R/sfnet/filter.json" "$R/$name/"
  fi
  python train.py --config configs/quick.yaml --out "$R/$name" --set name=$name --set pose.source=net "$@" > "$R/$name.log" 2>&1 \
    || echo "$name failed: see $R/$name.log"
  [ "$name" = sfnet ] && mkdir -p "$R/sfnet" && touch "$R/sfnet/.done"
  echo "done: $name"
' < "$R/jobs.txt"
python - "$R" <<'EOF'
import json, pathlib, sys
r = pathlib.Path(sys.argv[1])
print("| run | logged steps with > 50 % of disparities saturated | max disp_high | max disp_low | max CV | collapsed (CV) | d1 | AbsRel | SqRel | RMS | constant: AbsRel |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for d in sorted(p for p in r.iterdir() if (p / "metrics.json").is_file()):
    log = [json.loads(l) for l in (d / "metrics.jsonl").open()]
    log = [x for x in log if x.get("stage") == "stage3" and "train/disp_high" in x]
    sat = [x["step"] for x in log if x["train/disp_high"] + x["train/disp_low"] > 0.5]
    m = json.loads((d / "metrics.json").read_text())
    dm, c = m["depth"], m["depth_constant"]
    span = f"{len(sat)} of {len(log)} ({sat[0]}-{sat[-1]})" if sat else f"0 of {len(log)}"
    print(f"| {d.name} | {span} | {max(x['train/disp_high'] for x in log):.3f} | "
          f"{max(x['train/disp_low'] for x in log):.3f} | {max(x['train/depth_cv'] for x in log):.2f} | "
          f"{'yes' if m['collapsed'] else 'no'} ({m['depth_cv']:.3f}) | {dm['d1']:.3f} | {dm['abs_rel']:.3f} | "
          f"{dm['sq_rel']:.3f} | {dm['rms']:.3f} | {c['abs_rel']:.3f} |")
EOF
