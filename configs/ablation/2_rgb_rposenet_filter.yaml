# Table 2 row 2: DepthNet + R-PoseNet, photometric (RGB) supervision, with the filter.
supervision: photometric
# No teacher flow, so PoseNet's own pose (the paper's), whatever pose the config below sets.
pose: {input: rgb, source: net, flow_length: parallax, photo_refine: 0, photo_keep: rotation}
filter: {enabled: true}
