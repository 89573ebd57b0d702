# KITTI raw (paper section 4.3): outdoor, depth up to 80 m, Garg crop.
name: kitti
data: {dataset: kitti, root: /path/to/kitti_raw, height: 128, width: 416, offsets: [-1, 1], batch_size: 8, num_workers: 8}
depth: {min_depth: 0.1, max_depth: 100.0}
filter: {enabled: false}
stage1: {steps: 100000, lr: 1.0e-4, log_every: 100, ckpt_every: 2000, vis_every: 5000}
stage3: {steps: 200000, lr: 1.0e-4, log_every: 100, ckpt_every: 2000, vis_every: 5000}
eval: {min_depth: 1.0e-3, max_depth: 80.0, crop: garg}
