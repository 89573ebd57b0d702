# Tests and CI: all three stages and the evaluation on the `tiny` synthetic set in well under a minute.
name: tiny
device: cpu
data: {dataset: synthetic, preset: tiny, height: 48, width: 64, batch_size: 2}
seeds: {upsample: 2.0}
sfnet: {base_channels: 8, cspn_steps: 4}
depth: {num_layers: 18, encoder_width: 16, decoder_channels: 8}
pose: {base_channels: 8}
stage1: {steps: 6, lr: 1.0e-3, log_every: 2, ckpt_every: 3, vis_every: 6}
stage3: {steps: 6, lr: 1.0e-3, log_every: 2, ckpt_every: 3, vis_every: 6}
eval: {max_images: 4}
