# NYU Depth V2 raw video (paper section 4.1): 192x256, +-10 frame sources, NYU crop and caps.
name: nyu
data: {dataset: nyu_raw, root: /path/to/nyu_raw, height: 192, width: 256, offsets: [-10, 10], batch_size: 8, num_workers: 8}
stage1: {steps: 100000, lr: 1.0e-4, log_every: 100, ckpt_every: 2000, vis_every: 5000}
stage3: {steps: 200000, lr: 1.0e-4, log_every: 100, ckpt_every: 2000, vis_every: 5000}
eval: {min_depth: 0.1, max_depth: 10.0, crop: nyu}
