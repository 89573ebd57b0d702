# Table 2 row 3: DepthNet + F-PoseNet, flow supervision without propagation, no filter.
supervision: flow_noprop
pose: {input: flow}
filter: {enabled: false}
# No seeds without propagation, so the berHu term counts everywhere (configs/full.yaml sets a radius).
loss: {flow_seed_radius: 0.0}
