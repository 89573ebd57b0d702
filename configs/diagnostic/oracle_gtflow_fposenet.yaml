# Diagnostic, not a row of Table 2: DepthNet + F-PoseNet taught by a perfect teacher, the rigid flow
# of the ground-truth depth and pose (berHu target and F-PoseNet input), no filter. It separates what
# the student can learn from what SF-Net's flow gives it. Needs a dataset with depth and poses.
supervision: flow_gt
pose: {input: flow}
filter: {enabled: false}
# The true flow is right everywhere: the berHu term counts everywhere (configs/full.yaml sets a radius).
loss: {flow_seed_radius: 0.0}
