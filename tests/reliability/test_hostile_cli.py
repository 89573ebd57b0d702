"""Hostile inputs to the command lines (``train.py``, ``eval.py``, ``python -m data.synthetic``,
``python -m data.export_frames``, ``bench/``), and the config checks behind them.

What "a clear error" means here (as subprocesses, and in process through ``main(argv)``): exit
status 2, no traceback, and one stderr line starting with ``error:``, the last, that names the file
or option and what to do (:func:`reliability_support.assert_user_error`); never a hang (every
subprocess has a timeout).

The ops are in ``test_hostile_ops.py``, the datasets in ``test_hostile_data.py``; the table of what
was tried, with the outcome of each, is in ``tests/reliability/README.md``. The ``tiny`` set comes
from ``conftest.py``.
"""
from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
from reliability_support import (
    FULL_SHORT,
    SHORT_RUN,
    assert_user_error,
    edit_line as _edit_line,
    finished_run,
    run_script,
    train_cmd,
    user_error_in_process,
)


# ----------------------------------------------------------------------------------------------
# the command lines: train.py, eval.py, data.synthetic, data.export_frames, bench/


def _bound_cases():
    """(key, bound, inclusive, float field) of every configs.BOUNDS entry, in every section."""
    import typing

    import configs

    hints = typing.get_type_hints(configs.Config)  # each section's dataclass: stage1 / stage3 share one
    sections = {cls: tuple(name for name, t in hints.items() if t is cls) for cls in configs.BOUNDS}
    return [(f"{section}.{name}", lo, inclusive, typing.get_type_hints(cls)[name] is float)
            for cls, fields in configs.BOUNDS.items() for name, (lo, inclusive) in fields.items()
            for section in sections[cls]]


BOUND_CASES = _bound_cases()


@pytest.mark.parametrize("key, lo, inclusive, is_float", BOUND_CASES, ids=[c[0] for c in BOUND_CASES])
def test_config_rejects_values_out_of_range(key, lo, inclusive, is_float):
    import re

    from configs import ConfigError, load_config

    kind = float if is_float else int
    refused = [kind(lo - 1 if inclusive else lo)] + ([float("nan"), float("inf")] if is_float else [])
    for bad in refused:
        pattern = rf"^{re.escape(key)}: must be {'>=' if inclusive else '>'} {lo}, got {re.escape(repr(bad))}$"
        with pytest.raises(ConfigError, match=pattern):
            load_config(None, [f"{key}={bad!r}"])
    accepted = kind(lo if inclusive else lo + 0.5)
    section, name = key.split(".")
    assert getattr(getattr(load_config(None, [f"{key}={accepted!r}"]), section), name) == accepted


@pytest.mark.parametrize("text, needle", [
    ("name: x\nstage1: [1, 2\n", r"bad\.yaml: YAML error at line 3, column 1: while parsing a flow sequence"),
    ("name: !!python/object/apply:os.getcwd []\n", r"bad\.yaml: YAML error at line 1, column 7: .*python/object/apply"),
    ("\tname: x\n", r"bad\.yaml: YAML error at line 1, column 1: .*'\\t'"),
], ids=["unclosed list", "python tag", "tab"])
def test_config_names_the_file_of_a_yaml_error(tmp_path, text, needle):
    from configs import ConfigError, load_config

    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ConfigError, match=needle) as info:
        load_config(tmp_path / "bad.yaml")
    assert "\n" not in str(info.value), "one line: the script prints it as its last stderr line"
    with pytest.raises(ConfigError, match=r"^--set name=\{a: YAML error in the value at line 1, column 3"):
        load_config(None, ["name={a"])


SCRIPT_CASES = (
    "train/unknown key in the config", "train/wrong type in the config", "train/--set wrong type",
    "train/--set unknown key", "train/--set without =", "train/--set bad choice", "train/missing config file",
    "train/malformed YAML file", "train/malformed --set value", "train/python tag in YAML", "train/ckpt_every 0",
    "train/device cuda without CUDA", "train/device tpu", "train/data.root missing", "train/data.root empty",
    "train/NaN in intrinsics", "train/NaN in a pose", "train/--out holds a run", "train/--resume with other models",
    "train/checkpoint from another config", "train/truncated checkpoint", "train/checkpoint of another kind",
    "train/--resume with no run",
    "eval/no arguments", "eval/--run missing", "eval/--run without stage3.pt", "eval/--run whose data is gone",
    "eval/--run with another config's checkpoint", "eval/--checkpoint truncated", "eval/--checkpoint without --data",
    "eval/--checkpoint bad --dataset", "eval/predict --input missing", "eval/predict with a stage1 checkpoint",
    "synthetic/preview --data missing", "export_frames/--root missing", "bench_all/--only unknown",
    "summarize/not a results file",
)


def _script_cases(work: Path, tiny: Path, ref: Path, ref_cache: Path) -> dict:
    """Every hostile script invocation: id -> (argv, needles of the last stderr line).

    ``ref`` is a finished FULL_SHORT run; cases that need a run folder get their own copy, and
    every training case its own copy of the reference's seed cache (concurrent runs must not fill
    one cache).
    """
    cfg, runs = work / "cfg", work / "runs"
    cfg.mkdir()
    runs.mkdir()
    tiny_yaml = Path(__file__).resolve().parents[2] / "configs" / "tiny.yaml"
    (cfg / "unknown_key.yaml").write_text(f"base: {tiny_yaml}\nstage1: {{stepz: 3}}\n")
    (cfg / "wrong_type.yaml").write_text(f"base: {tiny_yaml}\ndata: {{height: 4.5}}\n")
    (cfg / "malformed.yaml").write_text("name: x\nstage1: [1, 2\n")
    (cfg / "python_tag.yaml").write_text("name: !!python/object/apply:os.getcwd []\n")

    def train(out, sets=(), config=None, root=tiny, resume=False):
        cache = work / "cache" / out
        shutil.copytree(ref_cache, cache)
        args = train_cmd(runs / out, root, cache, sets, resume)
        if config is not None:
            args[args.index("configs/tiny.yaml")] = str(config)
        return args

    def copy_run(name):
        shutil.copytree(ref, runs / name)
        return runs / name

    nan_K, nan_pose, empty = work / "nan_intrinsics", work / "nan_pose", work / "empty_root"
    shutil.copytree(tiny, nan_K)
    _edit_line(nan_K / "seq_000/intrinsics.txt", 0, "nan 0 31.5")
    shutil.copytree(tiny, nan_pose)
    _edit_line(nan_pose / "seq_000/poses.txt", 3, " ".join(["nan"] * 16))
    empty.mkdir()
    copy_run("again")
    copy_run("other_models")
    # a stage3.pt copied in from a run with another model config
    other = copy_run("other_ckpt")
    ck = torch.load(other / "stage3.pt", map_location="cpu", weights_only=True)
    ck["config"]["depth"]["encoder_width"] = 8
    torch.save(ck, other / "stage3.pt")
    # a truncated checkpoint (disk damage; a kill cannot leave one, see test_faults)
    trunc = copy_run("truncated_ckpt")
    data = (trunc / "stage3.pt").read_bytes()
    (trunc / "stage3.pt").write_bytes(data[: len(data) // 3])
    # a valid torch file that is not a checkpoint
    foreign = copy_run("foreign_ckpt")
    torch.save({"weights": torch.zeros(3)}, foreign / "stage3.pt")
    no_ckpt = runs / "no_stage3"
    no_ckpt.mkdir()
    shutil.copy(ref / "config.yaml", no_ckpt / "config.yaml")
    gone = copy_run("data_gone")
    (gone / "config.yaml").write_text((gone / "config.yaml").read_text().replace(str(tiny), str(work / "deleted_set")))
    ev = ["eval.py"]
    predict = ev + ["predict", "--input", str(tiny / "seq_000" / "rgb"), "--out", str(work / "pred"), "--checkpoint"]
    cases = {
        "train/unknown key in the config": (train("a", config=cfg / "unknown_key.yaml"), ["unknown config key", "stage1.stepz"]),
        "train/wrong type in the config": (train("b", config=cfg / "wrong_type.yaml"), ["data.height", "integer", "4.5"]),
        "train/--set wrong type": (train("c", ["stage1.steps=abc"]), ["stage1.steps", "expected an integer", "abc"]),
        "train/--set unknown key": (train("d", ["stage1.stepz=3"]), ["unknown config key", "stage1.stepz"]),
        "train/--set without =": (train("e", ["stage1.steps"]), ["--set expects key=value", "stage1.steps"]),
        "train/--set bad choice": (train("f", ["supervision=magic"]), ["supervision", "must be one of", "magic"]),
        "train/missing config file": (train("g", config=cfg / "nope.yaml"), ["nope.yaml", "does not exist"]),
        "train/malformed YAML file": (train("h", config=cfg / "malformed.yaml"), ["malformed.yaml"]),
        "train/malformed --set value": (train("i", ["name=[1"]), ["--set", "name"]),
        "train/python tag in YAML": (train("j", config=cfg / "python_tag.yaml"), ["python_tag.yaml"]),
        "train/ckpt_every 0": (train("k", [*SHORT_RUN, "stage3.ckpt_every=0", "stage3.steps=1"]), ["ckpt_every"]),
        "train/device cuda without CUDA": (train("l", ["device=cuda"]), ["cuda", "not available"]),
        "train/device tpu": (train("m", ["device=tpu"]), ["device", "tpu"]),
        "train/data.root missing": (train("n", root=work / "no_such_set"), ["no_such_set", "does not exist"]),
        "train/data.root empty": (train("o", root=empty), ["empty_root", "holds no sequence folder"]),
        "train/NaN in intrinsics": (train("p", root=nan_K), ["intrinsics.txt", "finite"]),
        "train/NaN in a pose": (train("q", root=nan_pose), ["poses.txt line 4", "non-finite"]),
        "train/--out holds a run": (train("again", FULL_SHORT), ["already holds a run", "--resume"]),
        "train/--resume with other models": (train("other_models", [*FULL_SHORT, "depth.encoder_width=8"], resume=True),
                                             ["--resume with a config whose models differ"]),
        "train/checkpoint from another config": (train("other_ckpt", FULL_SHORT, resume=True),
                                                 ["stage3.pt", "another model config", "encoder_width"]),
        "train/truncated checkpoint": (train("truncated_ckpt", FULL_SHORT, resume=True), ["stage3.pt", "cannot be read"]),
        "train/checkpoint of another kind": (train("foreign_ckpt", FULL_SHORT, resume=True),
                                             ["stage3.pt", "not a movingindoor checkpoint"]),
        "train/--resume with no run": (train("never_trained", FULL_SHORT, resume=True),
                                       ["--resume", "never_trained holds no run to resume"]),
        "eval/no arguments": (ev, ["give --run RUN_DIR"]),
        "eval/--run missing": (ev + ["--run", str(work / "no_run")], ["no_run", "is not a run folder"]),
        "eval/--run without stage3.pt": (ev + ["--run", str(no_ckpt)], ["stage3.pt", "does not exist"]),
        "eval/--run whose data is gone": (ev + ["--run", str(gone)], ["deleted_set", "does not exist"]),
        "eval/--run with another config's checkpoint": (ev + ["--run", str(other)], ["another model config"]),
        "eval/--checkpoint truncated": (ev + ["--checkpoint", str(trunc / "stage3.pt"), "--data", str(tiny),
                                              "--dataset", "synthetic"], ["stage3.pt", "cannot be read"]),
        "eval/--checkpoint without --data": (ev + ["--checkpoint", str(ref / "stage3.pt")], ["--checkpoint needs --data"]),
        "eval/--checkpoint bad --dataset": (ev + ["--checkpoint", str(ref / "stage3.pt"), "--data", str(tiny),
                                                  "--dataset", "nyu"], ["data.dataset", "must be one of"]),
        "eval/predict --input missing": (ev + ["predict", "--checkpoint", str(ref / "stage3.pt"), "--input",
                                               str(work / "no_video.mp4"), "--out", str(work / "pred0")],
                                         ["no_video.mp4", "neither a folder of images nor a video"]),
        "eval/predict with a stage1 checkpoint": (predict + [str(ref / "stage1.pt")], ["stage1.pt"]),
        "synthetic/preview --data missing": (["-m", "data.synthetic", "preview", "--data", str(work / "no_such_set"),
                                              "--out", str(work / "p.png")], ["no_such_set", "is not a folder"]),
        "export_frames/--root missing": (["-m", "data.export_frames", "--dataset", "tum", "--root",
                                          str(work / "no_such_set"), "--out", str(work / "frames")],
                                         ["no_such_set", "does not exist"]),
        "bench_all/--only unknown": (["bench/bench_all.py", "--tiny", "--only", "nosuchop"], ["--only", "nosuchop"]),
        "summarize/not a results file": (["bench/summarize.py", str(tiny / "meta.json")],
                                         ["meta.json", "is not a bench_all.py result"]),
    }
    assert set(cases) == set(SCRIPT_CASES)
    return cases


@pytest.fixture(scope="module")
def script_results(tmp_path_factory, tiny):
    """All hostile script runs, three at a time (each is mostly interpreter and torch start-up)."""
    base = tmp_path_factory.getbasetemp()
    ref = finished_run(base)
    cases = _script_cases(tmp_path_factory.mktemp("hostile_scripts"), tiny, ref, base / "cache")
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {k: pool.submit(run_script, argv, 300) for k, (argv, _) in cases.items()}
        return {k: (f.result(), cases[k][1]) for k, f in futures.items()}


@pytest.mark.parametrize("case", SCRIPT_CASES)
def test_script_fails_clearly(case, script_results):
    if case == "train/device cuda without CUDA" and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    proc, needles = script_results[case]
    assert_user_error(proc.returncode, proc.stderr, *needles)


# In process (``main(argv)``, no interpreter start-up): the other mistakes of each command line.


@pytest.fixture(scope="module")
def made(tmp_path_factory, tiny) -> dict:
    """Files the in-process cases point at: a finished run, a truncated and a foreign checkpoint and
    one holding a Python object, folders (empty, one frame, not a dataset, a video folder: no poses),
    two results files of different cards."""
    from data.export_frames import export_frames

    work = tmp_path_factory.mktemp("hostile_cli")
    ref = finished_run(tmp_path_factory.getbasetemp())
    data = (ref / "stage3.pt").read_bytes()
    (work / "truncated.pt").write_bytes(data[: len(data) // 3])
    torch.save({"weights": torch.zeros(3)}, work / "foreign.pt")
    torch.save({"models": {"depth": _PythonObject(), "pose": {}}, "step": 1}, work / "object.pt")
    export_frames("synthetic", tiny, work / "video", sequence="seq_000", show_progress=False)
    (work / "empty").mkdir()
    (work / "frames").mkdir()
    shutil.copy(tiny / "seq_000" / "rgb" / "000000.png", work / "frames")
    (work / "other").mkdir()
    (work / "other" / "notes.txt").write_text("not a synthetic set")
    for card in ("A", "B"):
        (work / f"{card}.json").write_text(json.dumps({"environment": {"card": card}, "results": []}))
    return {"ref": ref, "tiny": tiny, **{p.name: p for p in work.iterdir()}}


class _PythonObject:
    """Pickled by reference into a checkpoint: ``torch.load(weights_only=True)`` refuses it."""


def _cli_cases():
    """(id, module, argv from the files of ``made``, needles of the error line)."""
    ckpt = lambda f: lambda m: [*f(m), "--data", m["tiny"], "--dataset", "synthetic"]  # noqa: E731
    predict = lambda f: lambda m: ["predict", "--checkpoint", f(m), "--input", m["frames"], "--out", m["empty"] / "p"]  # noqa: E731
    return [
        ("train/no arguments", "train", lambda m: [], ["the following arguments are required: --config"]),
        ("train/flow_gt on a dataset without poses", "train",
         lambda m: train_cmd(m["empty"] / "run", m["video"], m["empty"] / "cache",
                             [*SHORT_RUN, "supervision=flow_gt", "data.dataset=video"])[1:],
         ["supervision: flow_gt needs", "video", "no poses"]),
        ("eval/--checkpoint of stage 1", "eval", ckpt(lambda m: ["--checkpoint", m["ref"] / "stage1.pt"]),
         ["stage1.pt", "needs a stage-3 checkpoint"]),
        ("eval/--checkpoint holding a Python object", "eval", ckpt(lambda m: ["--checkpoint", m["object.pt"]]),
         ["object.pt", "cannot be read safely"]),
        ("eval/--data missing", "eval", lambda m: ["--checkpoint", m["ref"] / "stage3.pt", "--data", m["empty"] / "no",
                                                   "--dataset", "synthetic"], ["--data", "no does not exist"]),
        ("train/--out cannot be made a folder", "train",
         lambda m: train_cmd(m["A.json"] / "run", m["tiny"], m["empty"] / "cache", SHORT_RUN)[1:],
         ["--out", "A.json/run cannot be made a folder"]),
        ("eval/--out in a missing folder", "eval", lambda m: ["--run", m["ref"], "--out", m["empty"] / "no" / "m.json"],
         ["--out", "does not exist"]),
        ("eval/predict --out is a file", "eval", lambda m: ["predict", "--checkpoint", m["ref"] / "stage3.pt", "--input",
                                                            m["frames"], "--out", m["A.json"]],
         ["A.json cannot be made a folder"]),
        ("eval/--checkpoint missing", "eval", ckpt(lambda m: ["--checkpoint", m["empty"] / "no.pt"]),
         ["no.pt", "does not exist"]),
        ("eval/--checkpoint of another kind", "eval", ckpt(lambda m: ["--checkpoint", m["foreign.pt"]]),
         ["foreign.pt", "not a movingindoor checkpoint"]),
        ("eval/predict truncated checkpoint", "eval", predict(lambda m: m["truncated.pt"]),
         ["truncated.pt", "cannot be read", "truncated"]),
        ("eval/predict --input empty", "eval", lambda m: ["predict", "--checkpoint", m["ref"] / "stage3.pt", "--input",
                                                          m["empty"], "--out", m["empty"] / "p"], ["empty", "holds no .png"]),
        ("eval/predict without --out", "eval", lambda m: ["predict", "--checkpoint", m["ref"] / "stage3.pt", "--input",
                                                          m["frames"]], ["eval.py predict", "--out"]),
        ("eval/predict --device tpu", "eval", lambda m: [*predict(lambda m: m["ref"] / "stage3.pt")(m), "--device", "tpu"],
         ["'tpu' is not a device"]),
        ("synthetic/unknown preset", "data.synthetic", lambda m: ["--preset", "huge", "--out", m["empty"] / "s"],
         ["--preset", "invalid choice", "huge"]),
        ("synthetic/negative seed", "data.synthetic", lambda m: ["--preset", "tiny", "--seed", "-1", "--out", m["empty"]],
         ["--seed must be >= 0"]),
        ("synthetic/--device tpu", "data.synthetic", lambda m: ["--preset", "tiny", "--device", "tpu", "--out", m["empty"]],
         ["--device tpu", "invalid device"]),
        ("synthetic/--out holds something else", "data.synthetic", lambda m: ["--preset", "tiny", "--out", m["other"]],
         ["other", "exists and does not hold this set"]),
        ("synthetic/preview unknown sequence", "data.synthetic", lambda m: ["preview", "--data", m["tiny"], "--sequence",
                                                                           "seq_9", "--out", m["empty"] / "p.png"],
         ["seq_9", "not a synthetic sequence folder"]),
        ("synthetic/preview of a folder without sequences", "data.synthetic",
         lambda m: ["preview", "--data", m["other"], "--out", m["empty"] / "p.png"], ["other", "holds no sequence folder"]),
        ("export_frames/unknown --dataset", "data.export_frames", lambda m: ["--dataset", "nyu", "--root", m["tiny"],
                                                                            "--out", m["empty"] / "f"],
         ["--dataset", "invalid choice", "nyu"]),
        ("export_frames/several sequences", "data.export_frames", lambda m: ["--dataset", "synthetic", "--root", m["tiny"],
                                                                            "--out", m["empty"] / "f"],
         ["2 sequences", "choose one with --sequence"]),
        ("export_frames/--out holds frames", "data.export_frames",
         lambda m: ["--dataset", "synthetic", "--root", m["tiny"], "--sequence", "seq_000", "--out", m["frames"]],
         ["frames", "already holds frames"]),
        ("export_frames/--height without --width", "data.export_frames",
         lambda m: ["--dataset", "synthetic", "--root", m["tiny"], "--out", m["empty"] / "f", "--height", "32"],
         ["give both --height and --width"]),
        ("bench_all/--sizes malformed", "bench.bench_all", lambda m: ["--sizes", "8x192"], ["'8x192'", "BxHxW"]),
        ("bench_cspn/--sizes it does not run", "bench.bench_cspn", lambda m: ["--tiny", "--sizes", "9x9x9"],
         ["--sizes 9x9x9", "this benchmark runs 2x12x16"]),
        ("bench_geometry/--ops unknown", "bench.bench_geometry", lambda m: ["--tiny", "--ops", "nosuch"],
         ["--ops", "nosuch"]),
        ("bench_warping/--device tpu", "bench.bench_warping", lambda m: ["--device", "tpu"], ["--device 'tpu'"]),
        ("bench_host/--size malformed", "bench.bench_host", lambda m: ["--size", "1x6"], ["'1x6'", "BxHxW"]),
        ("profile_ops/--ncu-summary missing", "bench.profile_ops", lambda m: ["--ncu-summary", m["empty"] / "ncu.csv"],
         ["ncu.csv"]),
        ("profile_ops/--only unknown", "bench.profile_ops", lambda m: ["--device", "cpu", "--size", "1x4x4", "--only",
                                                                       "nosuch"], ["--only", "nosuch"]),
        ("summarize/missing file", "bench.summarize", lambda m: [m["empty"] / "r.json"], ["r.json", "does not exist"]),
        ("summarize/two cards", "bench.summarize", lambda m: [m["A.json"], m["B.json"]], ["different cards", "'A', 'B'"]),
        ("summarize/no file", "bench.summarize", lambda m: [], ["the following arguments are required: paths"]),
    ]


CLI_CASES = _cli_cases()


@pytest.mark.parametrize("case, module, argv, needles", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_command_line_mistake_in_process(case, module, argv, needles, made, capsys):
    import importlib

    line = user_error_in_process(importlib.import_module(module).main, argv(made), capsys)
    for n in needles:
        assert n.lower() in line.lower(), f"{line!r} does not name {n!r}"


def test_ptxas_report_without_ptxas(monkeypatch, capsys):
    from bench import ptxas_report

    monkeypatch.setenv("PATH", "")
    assert "ptxas is not on PATH" in user_error_in_process(ptxas_report.main, [], capsys)


def test_a_bug_keeps_its_traceback(monkeypatch, capsys):
    """Only a UserError becomes an error: line: any other exception is a bug and propagates."""
    import cli
    from bench import summarize

    monkeypatch.setattr(summarize, "load", lambda paths: {}["environment"])  # a KeyError, as a bug would raise
    with pytest.raises(KeyError):
        summarize.main(["x.json"])
    assert "error:" not in capsys.readouterr().err

    @cli.entry_point
    def main(argv):
        raise ValueError("a bug")

    with pytest.raises(ValueError, match="a bug"):
        main([])
