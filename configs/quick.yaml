# The CPU main job (README's first command): the `quick` synthetic set, 2 CPU cores, < 20 minutes.
name: quick
data: {dataset: synthetic, preset: quick, height: 96, width: 128, batch_size: 4}
seeds: {upsample: 2.0}
sfnet: {base_channels: 8, cspn_steps: 16}
depth: {encoder_width: 32, decoder_channels: 8}
pose: {base_channels: 8}
stage1: {steps: 400, lr: 5.0e-4, log_every: 20, ckpt_every: 100, vis_every: 200}
stage3: {steps: 600, lr: 3.0e-4, log_every: 20, ckpt_every: 100, vis_every: 200}
