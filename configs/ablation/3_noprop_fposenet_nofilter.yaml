# Table 2 row 3: DepthNet + F-PoseNet, flow supervision without propagation, no filter.
supervision: flow_noprop
pose: {input: flow}
filter: {enabled: false}
