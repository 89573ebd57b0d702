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
from pathlib import Path

import yaml

from .schema import (  # noqa: F401  (the package's names)
    ConfigError, DataConfig, SeedConfig, SFNetConfig, DepthConfig, PoseConfig,
    StageConfig, LossConfig, FilterConfig, AugmentConfig, EvalConfig, Config,
    CHOICES, BOUNDS, UPPER_BOUNDS,
)


CONFIG_DIR = Path(__file__).resolve().parent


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
    if cfg.pose.photo_keep != "rotation" and cfg.pose.photo_refine == 0:
        raise ConfigError(f"pose.photo_keep: {cfg.pose.photo_keep} chooses what pose.photo_refine keeps; it needs "
                          f"pose.photo_refine > 0, got {cfg.pose.photo_refine}")
    if cfg.pose.photo_refine > 0 and cfg.pose.source != "flow":
        raise ConfigError(f"pose.photo_refine: {cfg.pose.photo_refine} refines the flow's pose by image alignment; it "
                          f"needs pose.source flow, got pose.source {cfg.pose.source}")
    if cfg.supervision == "photometric" and (cfg.pose.source == "flow" or cfg.pose.refine > 0):
        raise ConfigError(f"pose.source: {cfg.pose.source} with pose.refine {cfg.pose.refine} takes or fits the pose "
                          f"on the teacher flow, but supervision photometric has none; set pose.source net and "
                          f"pose.refine 0 (configs/ablation/1_rgb_rposenet_nofilter.yaml does)")
    if cfg.pose.source == "gt_rotation" and (cfg.supervision == "photometric" or cfg.pose.refine > 0):
        raise ConfigError(f"pose.source: gt_rotation takes the translation from the teacher flow given the true "
                          f"rotation; it needs a flow supervision and pose.refine 0, got supervision "
                          f"{cfg.supervision} and pose.refine {cfg.pose.refine}")
    if (cfg.pose.gt_error_deg > 0 or cfg.pose.gt_length_error > 0) and cfg.pose.source != "gt":
        raise ConfigError(f"pose.gt_error_deg {cfg.pose.gt_error_deg} / pose.gt_length_error {cfg.pose.gt_length_error} "
                          f"perturb the true pose; they need pose.source gt, got pose.source {cfg.pose.source}")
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


def load_run_config(path: str | Path, overrides=()) -> Config:
    """:func:`saved_config` of a run folder's ``config.yaml`` (the file itself, or its folder), with ``key=value``
    ``overrides`` applied (eval.py --set: the run evaluated under other settings)."""
    path = Path(path)
    data = _read_yaml((path / "config.yaml" if path.is_dir() else path).resolve())
    return saved_config(apply_overrides(data, overrides) if overrides else data)
