"""loss.min_seeds in a tiny run: with a count no pair reaches, stage 3's berHu term is zero at every
step (every pair is left out) and the run logs a share of 0; with 1 the pairs that have a seed count
(a positive share)
and the term is positive. The masks themselves: tests/test_training_losses.py."""
from __future__ import annotations

import json

import pytest

import train
from data import synthetic


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return synthetic.generate("tiny", 0, tmp_path_factory.mktemp("ms") / "tiny", progress=False)


def _stage3(tmp_path, tiny_set, n):
    out = tmp_path / f"n{n}"
    sets = [f"data.root={tiny_set}", "stage1.steps=2", "stage3.steps=3", "stage3.log_every=1",
            f"loss.min_seeds={n}", "data.batch_size=2", "filter.enabled=false"]
    assert train.main(["--config", "configs/tiny.yaml", "--out", str(out), "--no-eval",
                       *[a for s in sets for a in ("--set", s)]]) == 0
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    return [r for r in records if r["stage"] == "stage3"]


def test_pairs_under_the_count_are_left_out(tmp_path, tiny_set):
    none = _stage3(tmp_path, tiny_set, 10**6)
    assert len(none) == 3 and all(r["train/flow"] == 0 and r["train/seeded_pairs"] == 0 for r in none)
    some = _stage3(tmp_path, tiny_set, 1)
    assert all(r["train/seeded_pairs"] > 0 for r in some) and all(r["train/flow"] > 0 for r in some)
