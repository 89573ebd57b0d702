# Not a row of Table 2: PoseNet's own pose (the paper's) over configs/full.yaml's image-aligned flow pose,
# and SF-Net's flow wherever it lands (no in-view mask): full.yaml without the three switches that measured
# better. The sweeps in scripts/sweeps/ that measured PoseNet's pose on the GPU name it right after full.yaml,
# so they still run what they measured.
pose: {source: net, flow_length: parallax, photo_refine: 0, photo_keep: rotation}
loss: {teacher_in_view: false}
stage3: {ema: 0.0}
