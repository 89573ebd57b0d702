# Diagnostic, not a row of Table 2: the full method (SF-Net's flow as teacher and F-PoseNet input, filter)
# with the pose replaced by the true one (translation in the units of the normalised depth). It separates
# what the flow teaches from what the learned pose costs. Needs a dataset with depth and poses.
supervision: flow_prop
pose: {input: flow, source: gt, photo_refine: 0, photo_keep: rotation}  # over full.yaml's image-aligned pose
filter: {enabled: true}
