# Table 2 row 5: DepthNet + R-PoseNet, flow supervision with propagation, with the filter.
supervision: flow_prop
pose: {input: rgb}
filter: {enabled: true}
