# Table 2 row 1: DepthNet + R-PoseNet, photometric (RGB) supervision, no pure-rotation filter.
supervision: photometric
pose: {input: rgb}
filter: {enabled: false}
