"""Run configuration: nested frozen dataclasses loaded from YAML.

``load_config(path, overrides)`` reads a YAML file with ``yaml.safe_load``, applies ``--set a.b=v``
overrides, and builds the dataclasses. Unknown keys, values of the wrong type and counts, sizes or
rates out of range (``BOUNDS``, ``UPPER_BOUNDS``) raise ``ConfigError`` naming the key; YAML syntax errors and tags
(``!!python/...``) raise it naming the file or the ``--set`` item. A YAML file may name a ``base:``
file (relative to itself) whose values it overrides. Modules receive the part of the config they
need, never the whole thing.

The paper's ablation (Table 2) is spanned by three switches:
``supervision`` (photometric | flow_noprop | flow_prop), ``pose.input`` (rgb | flow) and
``filter.enabled``; each row has a file ``configs/ablation/*.yaml``. A fourth supervision,
``flow_gt``, is a diagnostic and not a method: the teacher flow (berHu target and F-PoseNet input)
is the rigid flow of the ground-truth depth and pose, so a run shows what DepthNet and PoseNet learn
from a perfect teacher (``configs/diagnostic/oracle_gtflow_fposenet.yaml``; needs a dataset with
depth and poses).
"""
from __future__ import annotations

import copy
import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from cli import UserError

CONFIG_DIR = Path(__file__).resolve().parent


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
    refine_dof: str = "all"  # pose.refine fits: all (rotation and translation) | translation (the rotation kept)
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
    cache_teacher: bool = True  # stage 3: keep SF-Net's flow of each training sample after its first use (and with pose.source flow the pose it implies, per orientation)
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
    flow_seed_radius: float = 0.0  # > 0: the berHu term counts only pixels within this many px of a seed (0 = everywhere)
    flow_seed_scope: str = "both"  # with flow_seed_radius: both (depth and pose learn near the seeds) | depth (the pose from every pixel)
    depth_pose_fit: str = "none"  # stage 3: the depth's berHu term uses the pose (PoseNet's or pose.source's) refit to the teacher flow given the full-resolution depth: none | rotation (a turn of the source camera) | all (models/pose_solver.py, 2 Gauss-Newton steps), so a wrong pose bends the depth less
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
    collapse_cv: float = 0.05  # depth coefficient of variation under which a model has collapsed
    max_images: int = 0  # 0 = all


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
    "pose.translation": ("net", "flow"),
    "depth.num_layers": (18, 34),
    "depth.norm": ("batch", "group"),
    "stage1.schedule": ("step", "cosine"),
    "stage3.schedule": ("step", "cosine"),
    "pose.input": ("flow", "rgb"),
    "loss.flow_seed_scope": ("both", "depth"),
    "loss.depth_pose_fit": ("none", "rotation", "all"),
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
    LossConfig: {"flow_seed_radius": (0, True), "pure_rotation_pose": (0, True), "min_seeds": (0, True)},
}
# Upper bounds, in the same form.
UPPER_BOUNDS = {DataConfig: {"val_fraction": (1, False), "fov_deg": (180, False)}, StageConfig: {"ema": (1, False)}}


def _check_bound(value, bound: tuple, key: str, upper: bool = False) -> None:
    lim, inclusive = bound
    inside = (value <= lim if inclusive else value < lim) if upper else (value >= lim if inclusive else value > lim)
    if not (math.isfinite(value) and inside):
        op = ("<=" if inclusive else "<") if upper else (">=" if inclusive else ">")
        raise ConfigError(f"{key}: must be {op} {lim}, got {value!r}")


def _coerce(value, tp, key: str):
    """Check (and gently convert) one YAML value against a field type."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        (inner, *_rest) = typing.get_args(tp)
        if isinstance(value, (int, float, str)) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return tuple(_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true/false, got {value!r} ({type(value).__name__})")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected an integer, got {value!r} ({type(value).__name__})")
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{key}: expected a number, got {value!r} ({type(value).__name__})")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{key}: expected a string, got {value!r} ({type(value).__name__})")
    raise ConfigError(f"{key}: unsupported field type {tp}")


def from_dict(cls, data: dict, prefix: str = ""):
    """Build dataclass ``cls`` from a nested dict; unknown keys and wrong types raise."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {', '.join(prefix + k for k in unknown)}; "
            f"known in {prefix.rstrip('.') or 'the top level'}: {', '.join(sorted(names))}"
        )
    kwargs = {}
    for name, value in data.items():
        key = prefix + name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = from_dict(tp, value, key + ".")
        else:
            kwargs[name] = _coerce(value, tp, key)
            if name in BOUNDS.get(cls, {}):
                _check_bound(kwargs[name], BOUNDS[cls][name], key)
            if name in UPPER_BOUNDS.get(cls, {}):
                _check_bound(kwargs[name], UPPER_BOUNDS[cls][name], key, upper=True)
            allowed = CHOICES.get(key)
            if allowed and kwargs[name] not in allowed:
                raise ConfigError(f"{key}: must be one of {', '.join(map(str, allowed))}, got {value!r}")
    return cls(**kwargs)


def to_dict(cfg) -> dict:
    """Plain nested dict (tuples as lists) for YAML/JSON/checkpoints."""

    def conv(v):
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return {k: (to_dict(v) if dataclasses.is_dataclass(v) else conv(v)) for k, v in dataclasses.asdict(cfg).items()}


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _yaml_problem(e: yaml.YAMLError) -> str:
    """PyYAML's complaint on one line (its message spans several, with an excerpt of the text).
    A tag such as ``!!python/object`` lands here too: ``safe_load`` has no constructor for it."""
    mark = getattr(e, "problem_mark", None)
    what = " ".join(x for x in (getattr(e, "context", None), getattr(e, "problem", None)) if x) or str(e)
    what = " ".join(what.split())
    return f"at line {mark.line + 1}, column {mark.column + 1}: {what}" if mark is not None else what


def _read_yaml(path: Path, seen: tuple = ()) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    if path in seen:
        raise ConfigError(f"config {path} includes itself through 'base'")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path}: YAML error {_yaml_problem(e)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    base = data.pop("base", None)
    if base is not None:
        data = _merge(_read_yaml((path.parent / base).resolve(), seen + (path,)), data)
    return data


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    """Apply ``a.b=v`` strings (v parsed as YAML) to a nested dict."""
    data = dict(data)
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for p in parts[:-1]:
            child = node.get(p, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {key}: {p} is not a section")
            node[p] = dict(child)
            node = node[p]
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item}: YAML error in the value {_yaml_problem(e)}") from None
    return data


def load_config(paths=None, overrides=()) -> Config:
    """Load and validate a config, then apply overrides.

    Args:
        paths: None (defaults), one YAML path, or a list of them merged in order (later files
            override earlier ones: e.g. a dataset config, then an ablation row).
        overrides: ``key=value`` strings.
    """
    if paths is None:
        paths = []
    elif isinstance(paths, (str, Path)):
        paths = [paths]
    data: dict = {}
    for p in paths:
        data = _merge(data, _read_yaml(Path(p).resolve()))
    return _checked(from_dict(Config, apply_overrides(data, overrides)))


def _checked(cfg: Config) -> Config:
    """Constraints between fields."""
    if cfg.depth.prior and (len(cfg.depth.prior) != 2 or min(cfg.depth.prior) < 1):
        raise ConfigError(f"depth.prior: expected [] or [h, w] with h, w >= 1, got {list(cfg.depth.prior)}")
    if cfg.pose.translation == "flow" and (cfg.pose.source != "net" or cfg.pose.refine > 0):
        raise ConfigError(f"pose.translation: flow takes PoseNet's rotation and the flow's translation; it needs "
                          f"pose.source net and pose.refine 0, got pose.source {cfg.pose.source} and pose.refine "
                          f"{cfg.pose.refine}")
    if cfg.pose.source == "gt_rotation" and (cfg.supervision == "photometric" or cfg.pose.refine > 0):
        raise ConfigError(f"pose.source: gt_rotation takes the translation from the teacher flow given the true "
                          f"rotation; it needs a flow supervision and pose.refine 0, got supervision "
                          f"{cfg.supervision} and pose.refine {cfg.pose.refine}")
    if cfg.stage1.depth_warmup:
        raise ConfigError(f"stage1.depth_warmup: stage 1 trains SF-Net alone, it has no DepthNet to warm up; got "
                          f"{cfg.stage1.depth_warmup}, set it to 0 (stage3.depth_warmup is the setting)")
    if cfg.depth.center_logits and cfg.depth.normalize == "none":
        raise ConfigError("depth.center_logits: true needs depth.normalize mean or mean_disp (centred "
                          "logits fix the depth's scale), got depth.normalize none; set one of them")
    if cfg.loss.flow_seed_radius > 0 and cfg.supervision in ("flow_noprop", "flow_gt"):
        raise ConfigError(f"loss.flow_seed_radius: {cfg.loss.flow_seed_radius} counts the berHu term near SF-Net's "
                          f"seeds, but supervision {cfg.supervision} has no seeds; set loss.flow_seed_radius: 0")
    if cfg.loss.min_seeds > 0 and cfg.supervision in ("photometric", "flow_noprop", "flow_gt"):
        raise ConfigError(f"loss.min_seeds: {cfg.loss.min_seeds} counts the berHu term of the pairs with that many "
                          f"SF-Net seeds, but supervision {cfg.supervision} has no seeds; set loss.min_seeds: 0")
    if not cfg.loss.depth_pose_fit_damping > 0:
        raise ConfigError(f"loss.depth_pose_fit_damping must be > 0, got {cfg.loss.depth_pose_fit_damping}")
    if cfg.loss.depth_pose_fit != "none" and cfg.supervision == "photometric":
        raise ConfigError(f"loss.depth_pose_fit: {cfg.loss.depth_pose_fit} refits the pose of the depth's berHu term "
                          f"to the teacher flow, but supervision photometric has no flow term; set loss.depth_pose_fit: none")
    if cfg.loss.pure_rotation_pose > 0 and (not cfg.filter.enabled or cfg.supervision == "photometric"
                                            or cfg.pose.source != "net"):
        raise ConfigError(f"loss.pure_rotation_pose: {cfg.loss.pure_rotation_pose} teaches PoseNet on the samples the "
                          f"filter drops, from their teacher flow; it needs filter.enabled true, a flow supervision and "
                          f"pose.source net, got filter.enabled {cfg.filter.enabled}, supervision {cfg.supervision}, "
                          f"pose.source {cfg.pose.source}")
    if cfg.loss.teacher_fb and cfg.supervision in ("photometric", "flow_gt"):
        raise ConfigError(f"loss.teacher_fb: true tests SF-Net's flow forward-backward, but supervision "
                          f"{cfg.supervision} has no SF-Net teacher; set loss.teacher_fb: false")
    return cfg


def saved_config(data: dict) -> Config:
    """The Config of a resolved config a run saved (its ``config.yaml``, a checkpoint's "config").
    A key added since it was written takes the value that rebuilds that run's models:
    ``depth.center_logits`` false (runs before it existed had free logits), ``pose.flow_scale`` 1
    (F-PoseNet's flow input before it existed)."""
    data = copy.deepcopy(data)
    depth = data.get("depth")
    if isinstance(depth, dict) and "center_logits" not in depth:
        depth["center_logits"] = False
    pose = data.get("pose")
    if isinstance(pose, dict) and "flow_scale" not in pose:
        pose["flow_scale"] = 1.0
    return _checked(from_dict(Config, data))


def load_run_config(path: str | Path) -> Config:
    """:func:`saved_config` of a run folder's ``config.yaml`` (the file itself, or its folder)."""
    path = Path(path)
    return saved_config(_read_yaml((path / "config.yaml" if path.is_dir() else path).resolve()))
