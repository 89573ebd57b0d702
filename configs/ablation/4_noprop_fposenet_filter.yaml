# Table 2 row 4: DepthNet + F-PoseNet, flow supervision without propagation, with the filter.
supervision: flow_noprop
pose: {input: flow}
filter: {enabled: true}
# No seeds without propagation, so the berHu term counts everywhere (configs/full.yaml sets a radius).
loss: {flow_seed_radius: 0.0}
