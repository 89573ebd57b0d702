"""Checkpoints: atomic writes (temporary file, fsync, rename), cleaning up after killed writes, and
the safe loader that checks a checkpoint's models against the config."""
from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import torch

from cli import UserError
from configs import Config, saved_config, to_dict

log = logging.getLogger(__name__)


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def atomic_write(path: Path, write) -> None:
    """``write(f)`` into a temporary file beside ``path`` (``.<name>.tmp<pid>``), fsync, then rename
    it over ``path``: a reader (or a resume after a kill) sees the old file or the new one, never
    part of one."""
    path = Path(path)
    tmp = _tmp_path(path)
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_save(obj, path: Path) -> None:
    """torch.save through :func:`atomic_write`."""
    atomic_write(path, lambda f: torch.save(obj, f))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def remove_stale_temporaries(path: Path) -> None:
    """Delete what killed :func:`atomic_write` calls for ``path`` left behind: files named
    ``.<name>.tmp<pid>`` beside it, nothing else (a checkpoint's temporary is as large as it)."""
    path = Path(path)
    pattern = re.compile(re.escape(f".{path.name}.tmp") + r"\d+")
    if not path.parent.is_dir():
        return
    for p in path.parent.iterdir():
        if pattern.fullmatch(p.name):
            log.info("removing %s, left by a write that was killed", p)
            p.unlink(missing_ok=True)


class CheckpointError(UserError, RuntimeError):
    """A checkpoint file that is missing, damaged, foreign, or made for other models."""


def load_checkpoint(path: Path, cfg: Config | None = None) -> dict:
    """Load a checkpoint safely (``weights_only=True``); check that its models were built with the
    same architecture settings as ``cfg`` (only the models it holds are compared, so an SF-Net
    checkpoint can be shared by runs that differ in PoseNet or supervision).

    Raises:
        CheckpointError: naming the file and what is wrong with it (torch's own message is left
            out: for a file with code in it, it advises an unsafe load).
    """
    import pickle

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except OSError as e:
        raise CheckpointError(f"checkpoint {path} cannot be read ({e.strerror})") from None
    except pickle.UnpicklingError:
        raise CheckpointError(f"checkpoint {path} cannot be read safely: it holds objects other than tensors and "
                              "plain containers, so it was not written by train.py") from None
    except Exception as e:  # torch's reader on a truncated or damaged file: RuntimeError, EOFError, KeyError...
        raise CheckpointError(f"checkpoint {path} cannot be read: it is truncated or not a torch file "
                              f"({type(e).__name__}); use an intact copy or train again") from e
    if not isinstance(ckpt, dict) or "models" not in ckpt or "step" not in ckpt:
        raise CheckpointError(f"checkpoint {path} is not a movingindoor checkpoint (no 'models'/'step'); "
                              "give a stage1.pt or stage3.pt written by train.py")
    if cfg is not None and "config" in ckpt:
        models = tuple(ckpt["models"])
        # The checkpoint's config read as a saved one: keys added since it was written take the
        # values its models were built with.
        theirs = arch_signature(to_dict(saved_config(ckpt["config"])), models)
        mine = arch_signature(to_dict(cfg), models)
        if mine != theirs:
            diff = {k: (theirs.get(k), mine.get(k)) for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k)}
            raise CheckpointError(f"checkpoint {path} was made with another model config: {diff} (checkpoint, now); "
                                  "use the config it was trained with")
    return ckpt


def arch_signature(cfgd: dict, models=("sfnet", "depth", "pose")) -> dict:
    """The config entries that change the parameter shapes of the named models, or what they compute
    from those parameters (DepthNet's logit centring, F-PoseNet's flow scale)."""
    sig = {}
    if "sfnet" in models:
        sig["sfnet"] = dict(cfgd.get("sfnet", {}), propagation=cfgd.get("supervision") != "flow_noprop")
    if "depth" in models:
        keys = ("num_layers", "encoder_width", "decoder_channels", "center_logits", "coords", "scales", "prior", "norm")
        sig["depth"] = {k: cfgd.get("depth", {}).get(k) for k in keys}
    if "pose" in models:
        sig["pose"] = cfgd.get("pose")
    return sig


def load_stage3_checkpoint(path: Path, cfg=None) -> dict:
    """:func:`load_checkpoint`, refusing (with the file named) a checkpoint that lacks the
    DepthNet and PoseNet, such as a stage-1 (SF-Net) one."""
    ckpt = load_checkpoint(path, cfg)
    models = ckpt["models"]
    if not isinstance(models, dict) or not {"depth", "pose"} <= set(models) or "config" not in ckpt:
        held = sorted(models) if isinstance(models, dict) else type(models).__name__
        raise CheckpointError(f"checkpoint {path} holds models {held} of stage {ckpt.get('stage', '?')!r}: "
                              "this needs a stage-3 checkpoint (stage3.pt: models 'depth' and 'pose', and its config)")
    return ckpt

