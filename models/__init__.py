"""movingindoor.models: the paper's networks (SF-Net, DepthNet, PoseNet) and pose transforms.

Every network takes plain constructor arguments (ints, floats, bools, strings), never a config, and
RGB images in [0, 1]. Frames follow :mod:`kernels`: ``flow_tgt_src`` in pixels (x, y), ``T_src_tgt``.
"""
from __future__ import annotations

from .depthnet import DepthNet, ResNetEncoder, disp_to_depth
from .layers import load_state
from .posenet import PoseNet
from .sfnet import SFNet
from .transforms import mat_to_pose_vec, pose_vec_to_mat, relative_pose_error

load_pretrained = load_state

__all__ = [
    "SFNet",
    "DepthNet",
    "ResNetEncoder",
    "PoseNet",
    "disp_to_depth",
    "load_state",
    "load_pretrained",
    "pose_vec_to_mat",
    "mat_to_pose_vec",
    "relative_pose_error",
]
