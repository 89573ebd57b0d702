"""Config loading: schema validation, overrides, merging, every shipped YAML file."""
import typing
from pathlib import Path

import pytest

from configs import Config, ConfigError, load_config, to_dict, from_dict

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def write(tmp_path, text, name="c.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_defaults_and_values(tmp_path):
    cfg = load_config(write(tmp_path, "name: x\nstage1: {steps: 7}\nloss: {flow: 2}\n"))
    assert cfg.name == "x" and cfg.stage1.steps == 7 and cfg.loss.flow == 2.0
    assert isinstance(cfg.loss.flow, float)
    assert cfg.stage3.steps == Config().stage3.steps


def test_unknown_key_names_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"stage1\.stepz"):
        load_config(write(tmp_path, "stage1: {stepz: 3}\n"))
    with pytest.raises(ConfigError, match="bogus"):
        load_config(write(tmp_path, "bogus: 1\n"))


@pytest.mark.parametrize(
    "text, key",
    [("stage1: {steps: 1.5}", "stage1.steps"), ("filter: {enabled: 1}", "filter.enabled"),
     ("name: 3", "name"), ("loss: {flow: abc}", "loss.flow"), ("data: 5", "data"),
     ("supervision: nope", "supervision"), ("pose: {input: depth}", "pose.input"),
     ("depth: {normalize: none, center_logits: true}", "depth.center_logits")],
)
def test_wrong_types_and_choices(tmp_path, text, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(write(tmp_path, text + "\n"))


def test_overrides(tmp_path):
    cfg = load_config(write(tmp_path, "name: x\n"), ["loss.flow=1e-3", "data.offsets=[-2, 2]", "ops=torch"])
    assert cfg.loss.flow == pytest.approx(1e-3) and cfg.data.offsets == (-2, 2) and cfg.ops == "torch"
    with pytest.raises(ConfigError, match="key=value"):
        load_config(None, ["loss.flow"])
    with pytest.raises(ConfigError, match="loss.nope"):
        load_config(None, ["loss.nope=1"])


def test_merge_and_base(tmp_path):
    write(tmp_path, "name: base\nstage1: {steps: 5, lr: 0.1}\n", "base.yaml")
    child = write(tmp_path, "base: base.yaml\nstage1: {steps: 9}\n", "child.yaml")
    row = write(tmp_path, "pose: {input: rgb}\n", "row.yaml")
    cfg = load_config([child, row])
    assert (cfg.name, cfg.stage1.steps, cfg.stage1.lr, cfg.pose.input) == ("base", 9, 0.1, "rgb")


def test_frozen_and_roundtrip():
    cfg = load_config(None)
    with pytest.raises(Exception):
        cfg.name = "y"
    assert from_dict(Config, to_dict(cfg)) == cfg


@pytest.mark.parametrize("base", ["quick.yaml", "full.yaml"])
@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")) + sorted((CONFIGS / "ablation").glob("*.yaml"))
                         + sorted((CONFIGS / "diagnostic").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_load(base, path):
    cfg = load_config([CONFIGS / base, path])
    assert isinstance(cfg, Config)


def test_photometric_rows_take_posenets_pose():
    """The photometric rows have no teacher flow to take a pose from: over quick.yaml's and full.yaml's
    flow pose they pin PoseNet's, and a photometric config with the flow's pose is refused by name."""
    for base in ("quick", "full"):
        for row in ("1_rgb_rposenet_nofilter", "2_rgb_rposenet_filter"):
            pose = load_config([CONFIGS / f"{base}.yaml", CONFIGS / "ablation" / f"{row}.yaml"]).pose
            assert (pose.source, pose.refine, pose.photo_refine) == ("net", 0, 0)
        assert load_config([CONFIGS / f"{base}.yaml", CONFIGS / "ablation" / "6_prop_fposenet_filter.yaml"]).pose.source == "flow"
    full6 = load_config([CONFIGS / "full.yaml", CONFIGS / "ablation" / "6_prop_fposenet_filter.yaml"]).pose
    assert (full6.flow_length, full6.photo_refine, full6.photo_keep) == ("depth", 3, "direction")
    with pytest.raises(ConfigError, match=r"^pose\.source: flow with pose\.refine 0 .*supervision photometric has none"):
        load_config(CONFIGS / "quick.yaml", ["supervision=photometric"])
    with pytest.raises(ConfigError, match=r"^pose\.source: net with pose\.refine 2 .*supervision photometric"):
        load_config(None, ["supervision=photometric", "pose.refine=2"])


def test_ablation_rows_span_table2():
    rows = {}
    for p in sorted((CONFIGS / "ablation").glob("*.yaml")):
        c = load_config(p)
        rows[p.name] = (c.supervision, c.pose.input, c.filter.enabled)
    assert set(rows.values()) == {
        ("photometric", "rgb", False), ("photometric", "rgb", True), ("flow_noprop", "flow", False),
        ("flow_noprop", "flow", True), ("flow_prop", "rgb", True), ("flow_prop", "flow", True)}


def test_saved_run_configs_keep_the_models_they_were_trained_with(tmp_path):
    """A resolved config.yaml written before depth.center_logits existed rebuilds its run's DepthNet
    (free logits); one written now keeps what it says; a fresh config gets the current default."""
    import yaml

    from configs import load_run_config, saved_config

    new = to_dict(load_config(None))
    assert new["depth"]["center_logits"] is True and new["depth"]["normalize"] == "mean_disp"
    old = {**new, "depth": {k: v for k, v in new["depth"].items() if k != "center_logits"}}
    old["depth"]["normalize"] = "mean"
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(old))
    cfg = load_run_config(tmp_path)
    assert cfg.depth.center_logits is False and cfg.depth.normalize == "mean"
    assert saved_config(old).depth.center_logits is False
    assert saved_config(new).depth.center_logits is True
    with pytest.raises(ConfigError, match="center_logits"):
        saved_config({**new, "depth": {**new["depth"], "normalize": "none"}})


def test_saved_run_configs_keep_their_posenet_flow_scale(tmp_path):
    """A config.yaml written before pose.flow_scale existed rebuilds its F-PoseNet with the flow
    input it had (scale 1); one written now keeps its value; the default is 50."""
    import yaml

    from configs import load_run_config, saved_config

    new = to_dict(load_config(None))
    assert new["pose"]["flow_scale"] == 50.0
    old = {**new, "pose": {k: v for k, v in new["pose"].items() if k != "flow_scale"}}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(old))
    assert load_run_config(tmp_path).pose.flow_scale == 1.0
    assert saved_config({**new, "pose": {**new["pose"], "flow_scale": 7.0}}).pose.flow_scale == 7.0
    assert saved_config(new).pose.flow_scale == 50.0


def test_old_checkpoints_load_with_their_saved_models(tmp_path):
    """A checkpoint whose config predates depth.center_logits and pose.flow_scale loads with its run's
    saved config (the eval path), and is refused against the current defaults (a resume would
    otherwise switch its DepthNet or F-PoseNet mid-training)."""
    import copy

    import torch

    import train
    from configs import saved_config

    old = to_dict(load_config(None))
    del old["depth"]["center_logits"], old["pose"]["flow_scale"]
    torch.save({"models": {"depth": {}, "pose": {}}, "step": 1, "config": copy.deepcopy(old)}, tmp_path / "stage3.pt")
    assert train.load_checkpoint(tmp_path / "stage3.pt", saved_config(old))["step"] == 1
    # Each current config below differs from the checkpoint's models in one of the two keys only.
    for differs, override in (("center_logits", "pose.flow_scale=1"), ("flow_scale", "depth.center_logits=false")):
        with pytest.raises(RuntimeError, match=f"another model config.*{differs}"):
            train.load_checkpoint(tmp_path / "stage3.pt", load_config(None, [override]))


def test_upper_bounds():
    """``UPPER_BOUNDS``: the value at or past the bound is refused (the lower bounds are tested for every
    key in tests/reliability/test_hostile_cli.py), one just inside is kept."""
    from configs import UPPER_BOUNDS, Config, DataConfig, StageConfig

    assert set(UPPER_BOUNDS) == {DataConfig, StageConfig}
    sections = typing.get_type_hints(Config).items()
    cases = [(f"{section}.{name}", hi, inclusive) for cls, bounds in UPPER_BOUNDS.items()
             for section in [s for s, c in sections if c is cls] for name, (hi, inclusive) in bounds.items()]
    assert {"data.val_fraction", "stage1.ema", "stage3.ema"} <= {c[0] for c in cases}
    for key, hi, inclusive in cases:
        for bad in [hi + 1.0] + ([] if inclusive else [float(hi)]):
            with pytest.raises(ConfigError, match=rf"^{key}: must be {'<=' if inclusive else '<'} {hi}, got {bad!r}$"):
                load_config(None, [f"{key}={bad!r}"])
        section, name = key.split(".")
        inside = hi - 0.5 if hi > 1 else hi - 0.25
        assert getattr(getattr(load_config(None, [f"{key}={inside}"]), section), name) == inside


@pytest.mark.parametrize("supervision", ["flow_noprop", "flow_gt"])
def test_seed_radius_needs_seeds(supervision):
    """The berHu term near the seeds is refused where there are no seeds (no propagation, the true
    flow); the ablation rows and diagnostics that run there set the radius to 0 over full.yaml's."""
    with pytest.raises(ConfigError, match=rf"^loss\.flow_seed_radius: 8\.0 .*supervision {supervision} has no seeds"):
        load_config("configs/full.yaml", [f"supervision={supervision}"])
    load_config("configs/full.yaml", [f"supervision={supervision}", "loss.flow_seed_radius=0"])
    for row in ("ablation/3_noprop_fposenet_nofilter", "ablation/4_noprop_fposenet_filter",
                "diagnostic/oracle_gtflow_fposenet", "diagnostic/truepose_gtflow"):
        assert load_config(["configs/full.yaml", f"configs/{row}.yaml"]).loss.flow_seed_radius == 0
    assert load_config(["configs/full.yaml", "configs/ablation/1_rgb_rposenet_nofilter.yaml"]).loss.flow_seed_radius == 8
