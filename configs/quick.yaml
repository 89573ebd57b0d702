# The CPU main job (README's first command): the `quick` synthetic set, 2 CPU cores, < 20 minutes.
# Beyond the paper (README, "Where this differs"; RESULTS.md, "The main result"): frames two apart, SF-Net's
# fill on the seeds' homography, the berHu term within 4 px of a seed for the depth (the pose's from every
# pixel), the filter's parallax test on each target-source pair, and CoordConv, flips and colour jitter in
# stage 3, DepthNet and PoseNet as the moving average of their stage-3 weights (stage3.ema), and stage 3's
# losses on the pose the teacher flow implies, its length fitted given the depth (pose.source flow,
# pose.flow_length depth): the full method's AbsRel 0.115 +- 0.011 (0.133 +- 0.004 with PoseNet's pose,
# 0.190 +- 0.012 without any of them; constant 0.147).
name: quick
data: {dataset: synthetic, preset: quick, height: 96, width: 128, batch_size: 4, offsets: [-2, 2]}
seeds: {upsample: 2.0}
sfnet: {base_channels: 8, cspn_steps: 16, fill_base: homography}
loss: {flow_seed_radius: 4.0, flow_seed_scope: depth}
filter: {pairs: sources}
depth: {encoder_width: 32, decoder_channels: 8, coords: true}
augment: {flip: true, color: 0.2}
pose: {base_channels: 8, source: flow, flow_length: depth}
stage1: {steps: 400, lr: 5.0e-4, log_every: 20, ckpt_every: 100, vis_every: 200}
stage3: {steps: 600, lr: 3.0e-4, ema: 0.99, log_every: 20, ckpt_every: 100, vis_every: 200}
