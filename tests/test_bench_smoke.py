"""CI smoke test of the benchmark suite (``bench/bench_all.py --tiny`` on the CPU) and its arithmetic."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import kernels
from bench import floor, summarize

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "bench/bench_all.py", "--tiny", "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    return proc, out


def test_bench_all_tiny_runs_and_prints_the_table(tiny_run):
    proc, _ = tiny_run
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    tail = proc.stdout[proc.stdout.index("== bench_all: combined results") :]
    header = next(line for line in tail.splitlines() if line.startswith("op "))
    assert header.split() == [summarize.TEXT_HEADERS.get(c, c) for c in summarize.TEXT_COLUMNS]
    assert "\n-- 2x12x16\n" in tail
    for op in kernels.__all__:
        assert f"\n{op} " in tail, f"{op} missing from the combined table"
    assert "== training step" in tail


def test_bench_all_tiny_writes_valid_json(tiny_run):
    proc, out = tiny_run
    assert proc.returncode == 0
    (path,) = out.glob("*.json")
    assert path.name.startswith("cpu_") and path.name.endswith("_tiny.json")
    record = json.loads(path.read_text())
    assert record["complete"] and not record["skipped"]
    assert {"card", "torch", "warp"} <= set(record["environment"])
    assert record["copy_bandwidth"]["gb_per_s"] > 0
    rows = record["results"]
    assert not [r for r in rows if r.get("error")]
    for op in kernels.__all__:
        mine = [r for r in rows if r["op"] == op]
        assert {r["mode"] for r in mine} >= {"fwd", "bwd", "fwd+bwd"}, op
        assert {"warp", "torch"} <= {summarize.impl_kind(r["impl"]) for r in mine}, op
        for r in mine:
            assert r["median_ms"] > 0 and r["floor_ms"] > 0
            assert r["floor_bytes"] == floor.floor_bytes(op, r["mode"], r["B"], r["H"], r["W"], r.get("C"))
    train = {r["impl"]: r for r in rows if r["op"] == "train_step"}
    assert set(train) == {"warp", "torch"}
    for r in train.values():
        assert r["median_ms"] > 0 and 0 < r["ops_share"]
        # The stages partition the step.
        stages = sum(r[f"seg_{s}_ms"] for s in ("teacher", "nets", "loss", "backward", "optimizer"))
        assert stages == pytest.approx(r["median_ms"], rel=0.5)
    text = summarize.markdown(summarize.load([path]))
    assert "| op | size | mode |" in text and "cspn_propagate" in text


def test_floor_bytes_by_hand():
    B, C, H, W = 2, 3, 4, 5
    px = B * H * W * 4  # bytes of one float32 channel
    # Warp forward: read image (3) and flow (2), write warped (3) and valid (1).
    assert floor.floor_bytes("bilinear_warp", "fwd", B, H, W, C) == 9 * px
    # Backward of the flow only: read grad (3), image (3), flow (2); write grad_flow (2).
    assert floor.floor_bytes("bilinear_warp", "fwd+bwd(flow)", B, H, W, C) == (9 + 10) * px
    # CSPN with a 2-channel flow: forward 2+8+2+1 read, 2 written; backward 2+2+8+2+1 read, 2+8 written.
    assert floor.floor_bytes("cspn_propagate", "fwd+bwd", B, H, W, 2) == (15 + 25) * px
    assert floor.floor_bytes("berhu", "bwd", B, H, W) == 7 * px
    with pytest.raises(ValueError, match="channel count C"):
        floor.floor_bytes("ssim", "fwd", B, H, W)
    with pytest.raises(KeyError, match="bwd\\(flow\\)"):
        floor.floor_bytes("ssim", "fwd+bwd(flow)", B, H, W, C)
    assert set(floor.FLOORS) == set(kernels.__all__)


def test_copy_bandwidth_counts_read_and_write():
    bw = floor.measure_copy_bandwidth(torch.device("cpu"), nbytes=4 * 2**20, reps=3, warmup=1)
    assert bw["bytes_per_copy"] == 8 * 2**20
    assert bw["gb_per_s"] == pytest.approx(bw["bytes_per_copy"] / (bw["median_ms"] * 1e-3) / 1e9)


def test_summary_takes_the_best_of_each_kind():
    base = {"op": "ssim", "B": 1, "H": 2, "W": 3, "mode": "fwd"}
    rows = [
        dict(base, impl="warp", median_ms=2.0),
        dict(base, impl="warp+graph", median_ms=1.0, floor_ms=0.25),
        dict(base, impl="torch", median_ms=8.0),
        dict(base, impl="grid_sample", median_ms=6.0),
        dict(base, impl="torch+graph", median_ms=3.0),
        dict(base, impl="torch.compile", error="RuntimeError: no"),
    ]
    (s,) = summarize.summary_rows(rows)
    assert (s["warp"], s["warp+graph"], s["torch"], s["torch+graph"]) == (2.0, 1.0, 6.0, 3.0)
    assert s.get("torch.compile") is None and s.get("x_compile") is None
    assert (s["x_torch"], s["x_graph"], s["floor_share"]) == (6.0, 3.0, 0.25)
    assert summarize.failures(rows) == ["ssim 1x2x3 torch.compile fwd: RuntimeError: no"]


def test_profile_ops_runs_every_op_on_the_cpu(tmp_path):
    """bench/profile_ops.py (the per-op kernel and host profile) at a tiny size: every op, both op
    sets, a row each with a wall time and a host profile, and the environment in the JSON."""
    from bench import profile_ops

    profile_ops.main(["--size", "1x9x11", "--device", "cpu", "--iters", "2", "--out", str(tmp_path)])
    record = json.loads((tmp_path / "profile_1x9x11.json").read_text())
    assert record["environment"]["card"] == "cpu"
    rows = {(r["op"], r["impl"]) for r in record["rows"]}
    assert rows == {(op, impl) for op in profile_ops.make_cases(1, 9, 11, torch.device("cpu")) for impl in ("warp", "torch")}
    assert all(r["wall_ms_per_call"] > 0 and "function calls" in r["host_profile"] for r in record["rows"])
    assert {op for op, _ in rows} == set(kernels.__all__)


def test_ncu_summary_one_line_per_kernel(tmp_path):
    """bench/profile_ops.py --ncu-summary on a hand-written ncu --csv log: the first launch of each
    kernel, its metrics by short name; ncu's own log lines are ignored."""
    from bench import profile_ops

    head = '"ID","Process ID","Kernel Name","Metric Name","Metric Unit","Metric Value"\n'
    body = ("==PROF== Connected to process 1\n" + head
            + '"0","1","k_a(int)","gpu__time_duration.sum","ns","1,200"\n'
            + '"0","1","k_a(int)","sm__warps_active.avg.pct_of_peak_sustained_active","%","15.5"\n'
            + '"1","1","k_b","launch__registers_per_thread","reg","96"\n'
            + '"2","1","k_a(int)","gpu__time_duration.sum","ns","9,999"\n')  # fmt: skip
    (tmp_path / "ncu.csv").write_text(body)
    assert profile_ops.ncu_summary(str(tmp_path / "ncu.csv")) == [
        "k_a ns=1,200 | sm__warps_active%=15.5", "k_b registers_per_thread=96"]


def test_bench_host_times_every_op_both_ways(tmp_path):
    """bench/bench_host.py (host time of eager op calls) at a tiny size: one row per op with a
    positive time for the Warp op and for its reference, and the JSON written."""
    from bench import bench_host, profile_ops

    rows = bench_host.main(["--reps", "2", "--rounds", "1", "--out", str(tmp_path)])
    assert [r["op"] for r in rows] == list(profile_ops.make_cases(1, 6, 8, torch.device("cpu")))
    assert all(r["warp_us"] > 0 and r["torch_us"] > 0 for r in rows)
    assert len(list(tmp_path.glob("host_cpu_*.json"))) == 1


def _record(card: str, rows: list[dict]) -> dict:
    return {"environment": {"card": card}, "results": rows}


def _op_rows(op: str, size: tuple, **ms) -> list[dict]:
    B, H, W = size
    return [{"op": op, "B": B, "H": H, "W": W, "mode": "fwd+bwd", "impl": impl, "median_ms": t}
            for impl, t in ms.items()]


def test_headline_and_targets_compare_the_best_of_each_side():
    """--headline: the fastest Warp variant against the better of graph replay and torch.compile;
    --targets: x eager / x best at both sizes, a missed target (< 10x eager, < 2x best) in bold."""
    rows = (_op_rows("ssim", (8, 192, 256), **{"warp": 0.5, "warp+graph": 0.1, "torch": 2.0, "torch+graph": 0.4,
                                               "torch.compile": 0.3})
            + _op_rows("ssim", (4, 480, 640), **{"warp+graph": 0.2, "torch": 1.0, "torch+graph": 0.6,
                                                 "torch.compile": 0.9})
            + [{"op": "train_step", "impl": impl, "B": 8, "H": 192, "W": 256, "median_ms": t}
               for impl, t in (("warp", 50.0), ("torch", 100.0), ("warp+graph", 20.0), ("torch+graph", 25.0))])
    head = summarize.headline([_record("card A", rows)])
    assert "| ssim | 0.1 vs 0.3 ms (3×) |" in head  # compile (0.3) beats graph replay (0.4)
    assert "| training step, eager (ops: warp vs torch) | 50 vs 100 ms (2×) |" in head
    assert "| training step, CUDA graph (ops: warp vs torch) | 20 vs 25 ms (1.25×) |" in head
    targets = summarize.targets(_record("card A", rows))
    # 8x192x256: 20x eager (met), 3x best (met); 4x480x640: 5x eager, 3x best (0.6 / 0.2); no floor.
    assert "| ssim | 20 / 3 (0.1) | **5** / 3 (0.2) | **–** |" in targets
    assert "| training step (8x192x256) | eager 2×, graph-replayed **1.25**× | | |" in targets


def test_benchmarks_md_tables_are_summarize_output():
    """Every table BENCHMARKS.md gives under a `python bench/summarize.py ...` line is that command's
    output on the committed JSON, verbatim; and bench/results/ holds exactly the files it cites."""
    import re
    import shlex

    doc = (ROOT / "BENCHMARKS.md").read_text()
    commands = re.findall(r"^`python bench/summarize\.py ([^`]+)`:$", doc, flags=re.M)
    assert len(commands) >= 3
    cwd = os.getcwd()
    try:
        os.chdir(ROOT)
        for args in commands:
            text = summarize.main(shlex.split(args))
            assert f"`python bench/summarize.py {args}`:\n\n{text}\n" in doc, f"BENCHMARKS.md differs from: {args}"
    finally:
        os.chdir(cwd)
    cited = set(re.findall(r"bench/results/[\w./*{},-]+\w", doc))
    held = {str(p.relative_to(ROOT)) for p in (ROOT / "bench" / "results").rglob("*") if p.is_file()}
    import fnmatch

    assert all(any(fnmatch.fnmatch(h, c) for c in cited) for h in held), sorted(held)
    assert all(any(fnmatch.fnmatch(h, c) for h in held) for c in cited), sorted(cited)
