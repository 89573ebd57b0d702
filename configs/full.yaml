# GPU training on the `full` synthetic set at the paper's 192x256.
name: full
data: {dataset: synthetic, preset: full, height: 192, width: 256, batch_size: 8, num_workers: 4}
sfnet: {base_channels: 32, cspn_steps: 16, fill_base: homography}
# Measured on `medium` (RESULTS.md, "Earlier switches on medium"): with these
# the full method's AbsRel is 0.125-0.127 against 0.455 without them (constant 0.143). teacher_in_view
# (RESULTS.md, "The ablation on the GPU"): 0.119 +- 0.006 against 0.127 +- 0.021 over five paired draws.
loss: {flow_seed_radius: 8.0, teacher_in_view: true}
depth: {coords: true}
augment: {flip: true, color: 0.2}
# Stage 3's losses on the flow's pose, its rotation and direction refined by aligning the images given
# DepthNet's depth, the length fitted given it (RESULTS.md, "The ablation on the GPU"): on `medium` AbsRel
# 0.125 +- 0.012 over ten draws (before teacher_in_view) and the pose 0.42-0.50 / 18-30 deg off, against the
# flow's pose 0.109 / 0.150 (52 deg) and PoseNet's 0.142 +- 0.009 (53-55 deg; constant 0.143). The photometric
# rows pin PoseNet's.
pose: {base_channels: 16, source: flow, flow_length: depth, photo_refine: 3, photo_keep: direction}
stage1: {steps: 4000, lr: 2.0e-4, log_every: 50, ckpt_every: 500, vis_every: 1000}
# DepthNet and PoseNet as the moving average of their stage-3 weights (RESULTS.md, "The ablation on the GPU"): on
# `medium` 0.109 +- 0.007 against 0.122 +- 0.006 over three paired draws (-0.013 +- 0.011), each better;
# 0.115 +- 0.008 over seven seeds.
stage3: {steps: 6000, lr: 1.0e-4, log_every: 50, ckpt_every: 500, vis_every: 1000, ema: 0.99}
