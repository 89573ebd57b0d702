"""Determinism: two training runs with the same seed and ``deterministic=true`` on the CPU log the
same losses at every step and end with bit-identical weights.

Both runs are FULL_SHORT (seeds, stage 1, the filter, stage 3; every step logged), started as
separate ``train.py`` processes, so nothing is shared but the inputs. Only the timing fields of
``metrics.jsonl`` (``examples_per_s``) may differ. The first run is the reference that the
kill-and-resume test of ``test_faults.py`` also compares against.
"""
from __future__ import annotations

import json

import torch
from reliability_support import finished_run


def _records(run):
    out = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        r.pop("examples_per_s")
        out.append(r)
    return out


def test_two_runs_log_identical_losses_and_weights(tmp_path_factory):
    base = tmp_path_factory.getbasetemp()
    first, second = finished_run(base), finished_run(base, "reference_again")
    a, b = _records(first), _records(second)
    assert [(r["stage"], r["step"]) for r in a] == [("stage1", s) for s in (1, 2, 3)] + [("stage3", s) for s in (1, 2, 3)]
    for ra, rb in zip(a, b):
        assert ra == rb, f"{ra['stage']} step {ra['step']}: {ra} vs {rb}"
    assert len(a) == len(b)
    assert json.loads((first / "filter.json").read_text()) == json.loads((second / "filter.json").read_text())
    for stage in ("stage1", "stage3"):
        ca = torch.load(first / f"{stage}.pt", map_location="cpu", weights_only=True)
        cb = torch.load(second / f"{stage}.pt", map_location="cpu", weights_only=True)
        for model, state in ca["models"].items():
            for name, t in state.items():
                assert torch.equal(t, cb["models"][model][name]), f"{stage} {model}.{name} differs between the runs"
        assert torch.equal(ca["rng"], cb["rng"])
