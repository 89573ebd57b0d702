# TUM RGB-D (e.g. the 37-frame fr1/xyz sample in ../shared/data): self-supervised, scored on its depth.
# SF-Net's fill on the seeds' homography and the berHu term within 4 px of a seed (beyond the paper): on
# the TUM and 7-Scenes samples they take the full method from AbsRel 0.172 / 0.179 to 0.123 / 0.159, three
# seeds each (RESULTS.md, "Real video").
# CoordConv, flips and colour jitter (as full.yaml): 0.112 / 0.090 / 0.109 against 0.110 / 0.121 / 0.117 without them,
# three paired stage-3 seeds on one SF-Net (-0.012 +- 0.017), the pose closer in each (RESULTS.md, "Real video").
name: tum
# Sources four frames from the target (beyond the paper): the parallax over DIS's EPE is 2.28 there against 1.27 two
# apart (scripts/parallax_budget.py), and the depth 0.121 +- 0.008 against 0.130 +- 0.002 on the same held-out
# targets, three paired seeds, each better (RESULTS.md, "Real video"). Held out: the last 30% of the 37 frames
# (11), scored as the 7 targets whose sources two apart lie in them (eval.offsets); a 4-frame gap; the first 22
# frames (14 items) for training (data/splits.py frame_split).
data: {dataset: tum, root: ../shared/data/tum_fr1_xyz, height: 96, width: 128, offsets: [-4, 4], batch_size: 4,
       val_fraction: 0.3}
seeds: {upsample: 2.0}
sfnet: {base_channels: 16, fill_base: homography}
depth: {coords: true}
augment: {flip: true, color: 0.2}
loss: {flow_seed_radius: 4.0}
stage1: {steps: 300, lr: 5.0e-4, log_every: 20, ckpt_every: 100, vis_every: 100}
stage3: {steps: 400, lr: 3.0e-4, log_every: 20, ckpt_every: 100, vis_every: 100}
eval: {min_depth: 0.1, max_depth: 10.0, offsets: [-2, 2]}
