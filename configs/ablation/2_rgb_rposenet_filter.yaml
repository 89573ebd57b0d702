# Table 2 row 2: DepthNet + R-PoseNet, photometric (RGB) supervision, with the filter.
supervision: photometric
pose: {input: rgb}
filter: {enabled: true}
