# Table 2 row 6 (the full method): DepthNet + F-PoseNet, flow supervision with propagation, filter.
supervision: flow_prop
pose: {input: flow}
filter: {enabled: true}
