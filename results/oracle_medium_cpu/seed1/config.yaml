name: oracle_medium_s1
seed: 1
device: auto
ops: warp
deterministic: false
supervision: flow_gt
data:
  dataset: synthetic
  root: ''
  preset: medium
  generate_seed: 0
  device: auto
  height: 192
  width: 256
  offsets:
  - -1
  - 1
  batch_size: 8
  num_workers: 1
  cache_dir: ''
seeds:
  detector: sift
  ratio: 0.8
  mutual: true
  ransac: true
  upsample: 1.0
sfnet:
  base_channels: 32
  cspn_steps: 16
  seed_fill: true
depth:
  num_layers: 18
  min_depth: 0.1
  max_depth: 10.0
  normalize: mean_disp
  encoder_width: 64
  decoder_channels: 16
  center_logits: true
  pretrained_path: ''
pose:
  input: flow
  base_channels: 16
  flow_scale: 50.0
stage1:
  steps: 0
  lr: 0.0002
  weight_decay: 0.0
  grad_clip: 10.0
  log_every: 50
  ckpt_every: 500
  vis_every: 1000
stage3:
  steps: 1000
  lr: 0.0001
  weight_decay: 0.0
  grad_clip: 10.0
  log_every: 50
  ckpt_every: 500
  vis_every: 1000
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
  max_images: 200
