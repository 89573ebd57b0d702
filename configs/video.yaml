# Your own video: a folder of frames or a video file with the camera's intrinsics (data/video.py: the
# layout, intrinsics.txt, or --set data.fov_deg=DEGREES without it), e.g.
#   python train.py --config configs/video.yaml --set data.root=FOLDER_OR_VIDEO --out runs/my_video
# Held out: the last 20% of the frames (data.val_fraction), scored where a depth/ folder gives depth.
# Offsets: the camera should move a few centimetres between a target and its sources. +-2 frames suit
# a handheld camera at 30 fps (TUM fr1: ~1 cm a frame), though on the TUM sample +-4 gives the better depth
# (0.121 against 0.130, configs/tum.yaml; where depth and pose are recorded, scripts/parallax_budget.py ranks the
# offsets); for slower motion raise them or subsample with --set data.stride=N (offsets count the kept frames). Model sizes and steps as configs/tum.yaml: small
# enough for a CPU; on a GPU raise the steps and the size (e.g. height 192, width 256).
# SF-Net's fill on the seeds' homography and the berHu term within 4 px of a seed (beyond the paper): on
# the TUM and 7-Scenes samples they take the full method from AbsRel 0.172 / 0.179 to 0.123 / 0.159, three
# seeds each (RESULTS.md, "Real video").
# CoordConv, flips and colour jitter (on in tum.yaml and 7scenes.yaml) tie here: 0.120 / 0.128 / 0.136 against
# 0.129 / 0.129 / 0.133 on the TUM frames as a folder, three paired seeds, one d1 under the constant's: off.
name: video
data: {dataset: video, root: "", height: 96, width: 128, offsets: [-2, 2], batch_size: 4}
seeds: {upsample: 2.0}
sfnet: {base_channels: 16, fill_base: homography}
loss: {flow_seed_radius: 4.0}
stage1: {steps: 300, lr: 5.0e-4, log_every: 20, ckpt_every: 100, vis_every: 100}
stage3: {steps: 400, lr: 3.0e-4, log_every: 20, ckpt_every: 100, vis_every: 100}
eval: {min_depth: 0.1, max_depth: 10.0}
