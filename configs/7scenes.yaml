# Microsoft 7-Scenes (e.g. the 50-frame `chess` sample in ../shared/data), or a 3DMatch / SUN3D sequence
# in the same layout: self-supervised, scored on its depth.
#
# Offsets +-4: the handheld camera moves ~0.5 cm and 1.35 deg per frame (../shared/data/README.md). At
# 96x128 (fx = 585 / 5 = 117 px) and the desk's ~2 m, one frame gives 117 * 0.005 / 2 = 0.3 px of
# parallax, too little for depth to show in the flow; +-4 frames give 2 cm, 1.2 px, with 5.4 deg of
# rotation (~11 px of flow). Larger offsets leave fewer items of the 50 frames.
# Held out: the last 30% (15 frames, 7 items at +-4; the default 20% leaves 2), a 4-frame gap, and the
# first 31 frames (23 items) for training.
# The intrinsics are camera-intrinsics.txt's (the depth camera's f = 585), which fit the colour images
# only roughly (data/sevenscenes.py).
# SF-Net's fill on the seeds' homography and the berHu term within 4 px of a seed (beyond the paper): on
# the TUM and 7-Scenes samples they take the full method from AbsRel 0.172 / 0.179 to 0.123 / 0.159, three
# seeds each (RESULTS.md, "Real video").
# CoordConv, flips and colour jitter (as full.yaml): 0.149 / 0.148 / 0.149 against 0.162 / 0.156 / 0.160 without them,
# three paired stage-3 seeds on one SF-Net, each better, d1 0.833-0.836 against 0.796-0.804 (RESULTS.md, "Real video").
name: 7scenes
data: {dataset: 7scenes, root: ../shared/data/7scenes_chess, height: 96, width: 128, offsets: [-4, 4],
       batch_size: 4, val_fraction: 0.3}
seeds: {upsample: 2.0}
sfnet: {base_channels: 16, fill_base: homography}
depth: {coords: true}
augment: {flip: true, color: 0.2}
loss: {flow_seed_radius: 4.0}
stage1: {steps: 300, lr: 5.0e-4, log_every: 20, ckpt_every: 100, vis_every: 100}
stage3: {steps: 400, lr: 3.0e-4, log_every: 20, ckpt_every: 100, vis_every: 100}
eval: {min_depth: 0.1, max_depth: 10.0}
