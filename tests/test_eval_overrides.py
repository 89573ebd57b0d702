"""eval.py --set: a run evaluated under other settings (another validation split, fewer images) scores as the same
run with those settings written into its config.yaml, into --out alone (the run's own metrics.json stays); without
--out it is refused, and a key the schema lacks is named."""
from __future__ import annotations

import json
import shutil

import pytest
import yaml

import eval as eval_cli
import train
from data import synthetic
from evaluation.evaluate import evaluate_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = synthetic.generate("tiny", 0, tmp_path_factory.mktemp("ev") / "set", progress=False)
    out = tmp_path_factory.mktemp("ev_run") / "run"
    sets = [f"data.root={root}", "stage1.steps=2", "stage3.steps=2", "data.offsets=[-1,1]"]
    assert train.main(["--config", "configs/tiny.yaml", "--out", str(out), *[a for s in sets for a in ("--set", s)]]) == 0
    return out


def test_set_scores_as_the_edited_config(run, tmp_path):
    own = (run / "metrics.json").read_text()
    over = ["data.offsets=[-2,2]", "eval.max_images=3"]
    assert eval_cli.main(["--run", str(run), "--out", str(tmp_path / "m.json"), *[a for s in over for a in ("--set", s)]]) == 0
    got = json.loads((tmp_path / "m.json").read_text())
    assert (run / "metrics.json").read_text() == own  # the run's own score is left alone
    ref_run = tmp_path / "edited"
    shutil.copytree(run, ref_run)
    cfg = yaml.safe_load((ref_run / "config.yaml").read_text())
    cfg["data"]["offsets"], cfg["eval"]["max_images"] = [-2, 2], 3
    (ref_run / "config.yaml").write_text(yaml.safe_dump(cfg))
    want = evaluate_run(ref_run, tmp_path / "ref.json")
    assert got["images"] == want["images"] == 3 != json.loads(own)["images"]
    for part in ("depth", "depth_constant"):
        for k, v in want[part].items():
            assert got[part][k] == pytest.approx(v, rel=1e-6, abs=1e-9), (part, k)
    assert got["protocol"].endswith("the run's config with data.offsets=[-2,2] eval.max_images=3")


def test_set_needs_out_and_a_known_key(run, tmp_path, capsys):
    with pytest.raises(SystemExit):
        eval_cli.main(["--run", str(run), "--set", "eval.max_images=3"])
    assert "give --out FILE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_cli.main(["--run", str(run), "--out", str(tmp_path / "m.json"), "--set", "eval.no_such_key=1"])
    assert "unknown config key(s) eval.no_such_key" in capsys.readouterr().err


def test_eval_offsets_score_the_same_targets_with_the_training_filter(run, tmp_path):
    """eval.offsets: the validation items' sources; the depth as with data.offsets set to them (the same held-out
    targets), the filter scored on the training items the run decided on."""
    own = json.loads((run / "metrics.json").read_text())
    every = ["--set", "eval.max_images=0"]
    for name, sets in (("e", ["--set", "eval.offsets=[-2,2]"]), ("d", ["--set", "data.offsets=[-2,2]"]), ("f", [])):
        assert eval_cli.main(["--run", str(run), "--out", str(tmp_path / f"{name}.json"), *every, *sets]) == 0
    by_eval, by_data, at_own = (json.loads((tmp_path / f"{f}.json").read_text()) for f in "edf")
    assert by_eval["images"] == by_data["images"] < at_own["images"]  # the narrower offsets' targets are more
    for part in ("depth", "depth_constant"):
        for k, v in by_data[part].items():
            assert by_eval[part][k] == pytest.approx(v, rel=1e-6, abs=1e-9), (part, k)
    assert "filter" in own and by_eval["filter"] == own["filter"]
    assert "(their sources at [-2, 2])" in by_eval["protocol"]
