# ScanNet exports (paper section 4.3: a 40-scene subset).
name: scannet
data: {dataset: scannet, root: /path/to/scannet, height: 192, width: 256, offsets: [-10, 10], batch_size: 8, num_workers: 8}
stage1: {steps: 50000, lr: 1.0e-4, log_every: 100, ckpt_every: 2000, vis_every: 5000}
stage3: {steps: 100000, lr: 1.0e-4, log_every: 100, ckpt_every: 2000, vis_every: 5000}
eval: {min_depth: 0.1, max_depth: 10.0}
