"""The run configuration's schema: its frozen dataclasses with their defaults, the allowed values of
the string fields (``CHOICES``) and the ranges of the numeric ones (``BOUNDS``, ``UPPER_BOUNDS``).
Loading, overrides and the checks between fields live in the package (``configs/__init__.py``)."""
from __future__ import annotations

from dataclasses import dataclass, field

from cli import UserError


class ConfigError(UserError, ValueError):
    """A config file or override that does not match the schema."""


@dataclass(frozen=True)
class DataConfig:
    dataset: str = "synthetic"  # synthetic | nyu_raw | scannet | kitti | tum | 7scenes | video
    root: str = ""  # dataset folder; "" with dataset=synthetic: generate `preset` into the cache
    preset: str = "quick"  # synthetic preset generated when root is ""
    generate_seed: int = 0  # seed of the generated synthetic set
    device: str = "auto"  # where the synthetic renderer runs
    height: int = 96  # training resolution
    width: int = 128
    offsets: tuple[int, ...] = (-1, 1)  # source frames relative to the target (paper: +-10 on NYU)
    batch_size: int = 4
    num_workers: int = 0
    cache_dir: str = ""  # seeds and generated data; "" -> ~/.cache/movingindoor
    # Held-out frames of the real datasets: val = the last val_fraction of each sequence's frames (at
    # least one item's worth), train = the first ones, val_gap frames between them unused (-1 = the largest
    # |offset|). A root with splits.txt holds out whole sequences instead; synthetic always does.
    val_fraction: float = 0.2
    val_gap: int = -1
    stride: int = 1  # video: keep every stride-th frame (offsets count the kept frames)
    fov_deg: float = 0.0  # video: horizontal field of view when intrinsics.txt is absent; 0 = not given


@dataclass(frozen=True)
class SeedConfig:
    detector: str = "sift"  # sift | surf | auto | orb | akaze
    ratio: float = 0.8  # Lowe's ratio test
    mutual: bool = True
    ransac: bool = True  # fundamental-matrix RANSAC
    upsample: float = 1.0  # match on images upsampled by this factor (SIFT finds few keypoints at 96x128)


@dataclass(frozen=True)
class SFNetConfig:
    base_channels: int = 32
    cspn_steps: int = 16
    seed_fill: bool = True  # coarse flow = learned residual on a dense fill of the seeds (off = the paper's)
    fill_base: str = "none"  # none | homography: the fill rides on the seeds' homography flow (models/sfnet.py)


@dataclass(frozen=True)
class DepthConfig:
    num_layers: int = 18
    min_depth: float = 0.1
    max_depth: float = 10.0
    normalize: str = "mean_disp"  # mean_disp | mean | none (the paper's, Wang et al.'s, scale normalisation)
    encoder_width: int = 64  # ResNet stem width; < 64 for small CPU models (pretrained weights need 64)
    decoder_channels: int = 16
    center_logits: bool = True  # centre the disparity logits per image (no offset to saturate the sigmoid)
    coords: bool = False  # decoder stages also see the normalised pixel coordinates (CoordConv)
    prior: tuple[int, ...] = ()  # (h, w) of a learned disparity-logit layout map added at every scale; () = none
    norm: str = "batch"  # encoder normalisation: batch | group
    scales: tuple[int, ...] = (0, 1, 2, 3)  # output scales the stage-3 loss is taken at (0 = full resolution)
    pretrained_path: str = ""  # torchvision-format ResNet weights


@dataclass(frozen=True)
class PoseConfig:
    input: str = "flow"  # flow (F-PoseNet) | rgb (R-PoseNet)
    base_channels: int = 16
    flow_scale: float = 50.0  # F-PoseNet's multiplier of its normalised-coordinate flow input (RESULTS 0b)
    pose_scale: float = 0.01  # PoseNet's output multiplier (monodepth2's 0.01): the 6-vector is pose_scale x the head's mean
    source: str = "net"  # net: PoseNet's pose | flow: the pose the teacher flow implies by geometry (models/flow_pose.py) | gt: the true pose (a diagnostic; needs poses and depth) | gt_rotation: the true rotation with the translation the teacher flow implies given it (a diagnostic)
    flow_length: str = "parallax"  # pose.source flow: the translation's length from the parallax (no depth) | depth: fitted given DepthNet's depth
    refine: int = 0  # Gauss-Newton steps that fit the pose (PoseNet's or the flow's) to the teacher flow given the depth (0 = off)
    photo_refine: int = 0  # pose.source flow: Gauss-Newton steps per blur level that align the source image onto the target given DepthNet's depth, from the flow's pose; what is kept of it: pose.photo_keep (models/photo_pose.py; 0 = off)
    photo_keep: str = "rotation"  # pose.photo_refine keeps of the aligned pose: rotation (the translation refit to the teacher flow given it) | direction (the rotation and the translation's direction; the length fitted to the flow given the depth)
    refine_dof: str = "all"  # pose.refine fits: all (rotation and translation) | translation (the rotation kept)
    gt_error_deg: float = 0.0  # pose.source gt: each (sample, source) pose turned by this many degrees about a fixed random axis, its translation refit to the true rigid flow given the true depth (a diagnostic: how good a pose the depth needs)
    gt_length_error: float = 0.0  # pose.source gt: each (sample, source) translation's length times a fixed exp(N(0, this^2)) (a diagnostic)
    translation: str = "net"  # net: PoseNet's | flow: the teacher flow's given PoseNet's rotation (epipolar, no depth; PoseNet learns it by distillation)


@dataclass(frozen=True)
class StageConfig:
    steps: int = 1000
    lr: float = 1e-4
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    schedule: str = "step"  # step: lr halved at 75% of the steps | cosine: cosine decay to 0
    ema: float = 0.0  # > 0: the stage's result is the exponential moving average of its weights with this decay (0 = the last step's)
    depth_warmup: int = 0  # stage 3: DepthNet's lr rises linearly from lr / N to lr over the first N steps (PoseNet's starts at lr); 0 = off
    cache_teacher: bool = True  # stage 3: keep SF-Net's flow of each training sample after its first use, in up to half the device's free memory (with pose.source flow: of every sample and the pose it implies per orientation, before the first step)
    log_every: int = 20
    ckpt_every: int = 200
    vis_every: int = 500


@dataclass(frozen=True)
class LossConfig:
    ssim_alpha: float = 0.85  # photometric: alpha * SSIM + (1 - alpha) * L1 (the paper states 0.5)
    automask: bool = False  # stage 3: the photometric term counts a pixel only where its warped error is below the unwarped sources' (monodepth2's auto-masking)
    sf_smooth: float = 0.1  # SF-Net edge-aware flow smoothness (stage 1, on flow / image size)
    flow: float = 1.0  # lambda1: berHu rigid flow vs SF-Net flow (stage 3)
    photo: float = 1.0  # lambda2: photometric (stage 3)
    depth_smooth: float = 1e-3  # lambda3
    normal_smooth: float = 1e-3  # lambda4
    berhu_threshold: float = 0.2
    pose_distill: float = 1.0  # with pose.refine or pose.source flow: weight of PoseNet's L1 towards that pose (x 100)
    flow_to_pose: bool = True  # the flow term's gradient reaches PoseNet (false: the pose learns from the photometric term)
    teacher_fb: bool = False  # stage 3: the berHu term counts a pixel only where SF-Net's flow passes a forward-backward test with the reversed pair's flow (training/networks.forward_backward_mask)
    teacher_in_view: bool = False  # stage 3: SF-Net's flow counts (berHu term, the flow's pose and its length) only where it is finite and takes the pixel within a quarter of the image's larger side of the source image (training/networks.teacher_in_view): its fill of a few seeds can throw a homography thousands of px off (no effect without an SF-Net teacher)
    flow_seed_radius: float = 0.0  # > 0: the berHu term counts only pixels within this many px of a seed (0 = everywhere)
    flow_seed_scope: str = "both"  # with flow_seed_radius: both (depth and pose learn near the seeds) | depth (the pose from every pixel)
    depth_pose_fit: str = "none"  # stage 3: the depth's berHu term uses the pose (PoseNet's or pose.source's) refit to the teacher flow given the full-resolution depth: none | rotation (a turn of the source camera) | length (the translation's length alone) | all (models/pose_solver.py, 2 Gauss-Newton steps), so a wrong pose bends the depth less
    depth_pose_fit_damping: float = 1e-4  # the refit's Levenberg-Marquardt damping relative to the mean diagonal of its normal equations: larger keeps more of the pose where the flow determines it weakly
    min_seeds: int = 0  # stage 3: the berHu term of a target-source pair counts only when the pair has at least this many seeds (its depth's and its pose's; 0 = every pair)
    pure_rotation_pose: float = 0.0  # > 0: the samples the filter drops teach PoseNet alone in stage 3, its L1 (x 100) towards the rotation their teacher flow fits (the translation free), with this weight (0: dropped, the paper's)


@dataclass(frozen=True)
class FilterConfig:
    enabled: bool = True
    method: str = "parallax"  # parallax: residual of a rotation fit on refined matches (of the pairs `pairs` names)
    #                         # (data/rotation.py) | homography: the paper's outlier ratio on SF-Net's flow
    parallax_px: float = 0.25  # parallax (median residual, px at the training size) under which a sample is a rotation
    pairs: str = "widest"  # parallax: the pairs tested, widest (the sample's two outermost frames) | sources (each
    #                      # target-source pair; a rotation when every pair is: for sources two or more frames away)
    threshold: float = 0.2  # outlier ratio under which a pair is a pure rotation (paper: 20%)
    use_intrinsics: bool = True  # also require a rotation-like homography (K^-1 H K); false = paper's test alone
    rotation_tol: float = 0.005  # largest s_max / s_min - 1 of K^-1 H K for a rotation


@dataclass(frozen=True)
class AugmentConfig:
    """Stage-3 training augmentation (beyond the paper; models/augment.py)."""

    flip: bool = False  # mirror samples left-right (images, teacher flow, K, poses) with probability 0.5
    color: float = 0.0  # colour-jitter strength of DepthNet's input (0.2 = monodepth2's)


@dataclass(frozen=True)
class EvalConfig:
    min_depth: float = 0.1
    max_depth: float = 10.0
    crop: str = "none"  # none | nyu (rows 44:471, cols 40:601 at 640x480, scaled) | garg (KITTI)
    median_scaling: bool = True
    collapse_cv: float = 0.05  # depth coefficient of variation under which a depth is flat (and, without ground truth, collapsed)
    max_images: int = 0  # 0 = all
    batch_size: int = 8  # images per pass through the networks and the pose fits (the metrics are per image)
    # the validation items' source offsets, () = data.offsets: the held-out frames are the same (the split's last
    # share), so a run trained with wider offsets is scored on the targets the narrower ones leave
    offsets: tuple[int, ...] = ()


@dataclass(frozen=True)
class Config:
    name: str = "run"
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    ops: str = "warp"  # warp | torch: the Warp kernels or their plain-torch references
    deterministic: bool = False
    supervision: str = "flow_prop"  # photometric | flow_noprop | flow_prop | flow_gt (diagnostic oracle)
    data: DataConfig = field(default_factory=DataConfig)
    seeds: SeedConfig = field(default_factory=SeedConfig)
    sfnet: SFNetConfig = field(default_factory=SFNetConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    stage1: StageConfig = field(default_factory=StageConfig)
    stage3: StageConfig = field(default_factory=StageConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    @property
    def needs_sfnet(self) -> bool:
        """SF-Net is trained when it supervises, feeds F-PoseNet, or drives the rotation filter (its
        homography method; the parallax method uses feature matches)."""
        sfnet_filter = self.filter.enabled and self.filter.method == "homography"
        if self.supervision == "flow_gt":  # the ground truth teaches and feeds F-PoseNet
            return sfnet_filter
        return self.supervision != "photometric" or self.pose.input == "flow" or sfnet_filter


CHOICES = {
    "device": None,
    "ops": ("warp", "torch"),
    "supervision": ("photometric", "flow_noprop", "flow_prop", "flow_gt"),
    "data.dataset": ("synthetic", "nyu_raw", "scannet", "kitti", "tum", "7scenes", "video"),
    "seeds.detector": ("sift", "surf", "auto", "orb", "akaze"),
    "depth.normalize": ("mean", "mean_disp", "none"),
    "pose.refine_dof": ("all", "translation"),
    "pose.photo_keep": ("rotation", "direction"),
    "pose.translation": ("net", "flow"),
    "depth.num_layers": (18, 34),
    "depth.norm": ("batch", "group"),
    "stage1.schedule": ("step", "cosine"),
    "stage3.schedule": ("step", "cosine"),
    "pose.input": ("flow", "rgb"),
    "loss.flow_seed_scope": ("both", "depth"),
    "loss.depth_pose_fit": ("none", "rotation", "length", "all"),
    "sfnet.fill_base": ("none", "homography"),
    "pose.source": ("net", "flow", "gt", "gt_rotation"),
    "pose.flow_length": ("parallax", "depth"),
    "filter.method": ("parallax", "homography"),
    "filter.pairs": ("widest", "sources"),
    "eval.crop": ("none", "nyu", "garg"),
}


# Lower bounds of numeric fields: (bound, whether the bound itself is allowed). Checked by from_dict
# with the full key (stage1.ckpt_every, ...); NaN and infinity are outside every range.
BOUNDS = {
    StageConfig: {"steps": (0, True), "lr": (0, False), "weight_decay": (0, True), "grad_clip": (0, False),
                  "log_every": (1, True), "ckpt_every": (1, True), "vis_every": (1, True), "ema": (0, True),
                  "depth_warmup": (0, True)},
    DataConfig: {"height": (1, True), "width": (1, True), "batch_size": (1, True), "num_workers": (0, True),
                 "val_fraction": (0, False), "val_gap": (-1, True), "stride": (1, True), "fov_deg": (0, True)},
    PoseConfig: {"gt_error_deg": (0, True), "gt_length_error": (0, True), "photo_refine": (0, True)},
    LossConfig: {"flow_seed_radius": (0, True), "pure_rotation_pose": (0, True), "min_seeds": (0, True),
                 "depth_pose_fit_damping": (0, False)},
    EvalConfig: {"max_images": (0, True), "batch_size": (1, True)},
}
# Upper bounds, in the same form.
UPPER_BOUNDS = {DataConfig: {"val_fraction": (1, False), "fov_deg": (180, False)}, StageConfig: {"ema": (1, False)}}
