name: quick
seed: 0
device: auto
ops: warp
deterministic: false
supervision: photometric
data:
  dataset: synthetic
  root: /tmp/quick0
  preset: quick
  generate_seed: 0
  device: auto
  height: 96
  width: 128
  offsets:
  - -1
  - 1
  batch_size: 4
  num_workers: 0
  cache_dir: ''
seeds:
  detector: sift
  ratio: 0.8
  mutual: true
  ransac: true
  upsample: 2.0
sfnet:
  base_channels: 8
  cspn_steps: 16
  seed_fill: true
depth:
  num_layers: 18
  min_depth: 0.1
  max_depth: 10.0
  normalize: mean
  encoder_width: 32
  decoder_channels: 8
  pretrained_path: ''
pose:
  input: rgb
  base_channels: 8
stage1:
  steps: 800
  lr: 0.0005
  weight_decay: 0.0
  grad_clip: 10.0
  log_every: 20
  ckpt_every: 100
  vis_every: 200
stage3:
  steps: 2400
  lr: 0.0003
  weight_decay: 0.0
  grad_clip: 10.0
  log_every: 20
  ckpt_every: 100
  vis_every: 200
loss:
  ssim_alpha: 0.85
  sf_smooth: 0.1
  flow: 1.0
  photo: 1.0
  depth_smooth: 0.001
  normal_smooth: 0.001
  berhu_threshold: 0.2
filter:
  enabled: false
  threshold: 0.2
  use_intrinsics: true
  rotation_tol: 0.005
eval:
  min_depth: 0.1
  max_depth: 10.0
  crop: none
  median_scaling: true
  collapse_cv: 0.05
  max_images: 0
