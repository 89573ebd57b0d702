# Table 2 row 4: DepthNet + F-PoseNet, flow supervision without propagation, with the filter.
supervision: flow_noprop
pose: {input: flow}
filter: {enabled: true}
