# Diagnostic, not a row of Table 2: DepthNet taught by the rigid flow of the true depth and pose, with
# the true pose: what DepthNet learns when both the teacher and the pose are perfect (the student's
# ceiling under these losses and steps). Needs a dataset with depth and poses.
supervision: flow_gt
pose: {input: flow, source: gt, photo_refine: 0, photo_keep: rotation}  # over full.yaml's image-aligned pose
filter: {enabled: false}
# The true flow is right everywhere: the berHu term counts everywhere (configs/full.yaml sets a radius).
loss: {flow_seed_radius: 0.0}
