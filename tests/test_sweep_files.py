"""Every job of every sweep file in scripts/sweeps/ (scripts/sweep.py's format; depth_ceiling.txt holds
scripts/depth_ceiling.py's variants, ``NAME ARGS...``) parses and names a config that loads (the configs
exist, every --set key and value passes the schema and the checks between fields), so a sweep sent to a
GPU does not fail on a typo after its machine has started."""
import importlib.util
import shlex
from pathlib import Path

import pytest

from configs import load_config

ROOT = Path(__file__).resolve().parent.parent
SWEEPS = sorted((ROOT / "scripts" / "sweeps").glob("*.txt"))
CEILING = ROOT / "scripts" / "sweeps" / "depth_ceiling.txt"  # NAME ARGS... (no SHARE column)


def _sweep_module():
    spec = importlib.util.spec_from_file_location("sweep", ROOT / "scripts" / "sweep.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _read_jobs():
    return _sweep_module().read_jobs


def _config_args(args: list[str]) -> tuple[list[str], list[str]]:
    paths, sets, it = [], [], iter(args)
    for a in it:
        if a == "--config":
            paths.append(str(ROOT / next(it)))
        elif a == "--set":
            sets.append(next(it))
        elif a not in ("--no-eval", "--resume"):
            raise AssertionError(f"unexpected train.py argument {a!r} in {shlex.join(args)}")
    return paths, sets


@pytest.mark.parametrize("path", SWEEPS, ids=[p.name for p in SWEEPS])
def test_every_job_of_the_sweep_loads(path):
    if path == CEILING:
        jobs = [(line.split()[0], "-", shlex.split(line)[1:]) for line in
                (ln.split("#", 1)[0].strip() for ln in path.read_text().splitlines()) if line]
    else:
        jobs = _read_jobs()(path)
    assert jobs, f"{path.name} has no job"
    for name, _, args in jobs:
        paths, sets = _config_args(args)
        assert paths, f"{path.name}: job {name} names no --config"
        load_config(paths, sets)


def test_a_bad_job_is_caught(tmp_path):
    """The check above fails on a key the schema does not have (it is not vacuous)."""
    bad = tmp_path / "bad.txt"
    bad.write_text("a - --config configs/quick.yaml --set pose.no_such_key=1\n")
    name, _, args = _read_jobs()(bad)[0]
    with pytest.raises(Exception, match="no_such_key"):
        load_config(*_config_args(args))


def _sfnet_run(tmp_path, w, filt: dict):
    """A run folder holding a stage1.pt of weights ``w`` (with an optimizer state and step 7) and filter ``filt``,
    and an empty folder for export_sfnet's output."""
    import json

    import torch

    src = tmp_path / "src"
    src.mkdir()
    torch.save({"models": {"sfnet": {"w": w}}, "optimizer": {"state": {0: torch.ones(4)}}, "step": 7, "done": True},
               src / "stage1.pt")
    (src / "filter.json").write_text(json.dumps(filt))
    out = tmp_path / "out"
    out.mkdir()
    return src, out


def _import_with_sweep(sweep, tmp_path, out):
    """sweep.main --import ``out`` on a two-job file (sf, and child sharing it, finished before): the run folders."""
    jobs = tmp_path / "jobs.txt"
    jobs.write_text("sf - --config configs/quick.yaml\nchild sf --config configs/quick.yaml\n")
    runs = tmp_path / "runs"
    (runs / "child").mkdir(parents=True)
    (runs / "child" / ".done").touch()  # finished before: nothing is trained here
    assert sweep.main(["--jobs", str(jobs), "--runs", str(runs), "--import", str(out)]) == 0
    return runs


def test_a_shared_sfnet_travels_without_its_optimizer(tmp_path):
    """export_sfnet keeps stage1.pt's weights and everything else but the optimizer state, and the
    filter; --import puts them into the run folder of the job others share and counts it done, so
    the sweep does not train it again (its dependants copy it as from a job of the same call)."""
    import json

    import torch

    sweep = _sweep_module()
    w = torch.randn(5, 3)
    src, out = _sfnet_run(tmp_path, w, {"dropped": ["a"]})
    sweep.export_sfnet(src, out / "sf.tar")
    runs = _import_with_sweep(sweep, tmp_path, out)
    ck = torch.load(runs / "sf" / "stage1.pt", weights_only=True)
    assert "optimizer" not in ck and ck["step"] == 7 and ck["done"]
    torch.testing.assert_close(ck["models"]["sfnet"]["w"], w, rtol=0, atol=0)
    assert json.loads((runs / "sf" / "filter.json").read_text()) == {"dropped": ["a"]}
    assert (runs / "sf" / ".done").exists()
    import tarfile

    with tarfile.open(tmp_path / "bad.tar", "w") as tar:
        tar.add(src / "filter.json", "config.yaml")
    with pytest.raises(SystemExit, match="expected stage1.pt"):
        sweep.import_sfnet(tmp_path / "bad.tar", tmp_path / "elsewhere")


def test_a_large_sfnet_travels_in_parts(tmp_path):
    """Over part_bytes, export_sfnet writes NAME.tar.00, .01, ... of at most that size (a GPU machine returns
    files of up to 16 MiB; the medium SF-Net is 30 MiB); --import joins them into the same weights, to the bit.
    A missing last part is refused with the file named, and nothing is unpacked."""
    import json

    import torch

    sweep = _sweep_module()
    w = torch.randn(300, 101)
    src, out = _sfnet_run(tmp_path, w, {"kept": [1]})
    written = sweep.export_sfnet(src, out / "sf.tar", part_bytes=50_000)
    assert [p.name for p in written] == [f"sf.tar.{i:02d}" for i in range(len(written))] and len(written) >= 3
    assert all(p.stat().st_size <= 50_000 for p in written) and not (out / "sf.tar").exists()
    assert sweep.export_sfnet(src, out / "sf.tar", part_bytes=50_000) == written  # again: the same parts
    runs = _import_with_sweep(sweep, tmp_path, out)
    ck = torch.load(runs / "sf" / "stage1.pt", weights_only=True)
    torch.testing.assert_close(ck["models"]["sfnet"]["w"], w, rtol=0, atol=0)
    assert "optimizer" not in ck and json.loads((runs / "sf" / "filter.json").read_text()) == {"kept": [1]}
    written[-1].unlink()
    with pytest.raises(SystemExit, match="sf.tar: not a whole tar"):
        sweep.import_sfnet(out / "sf.tar", tmp_path / "elsewhere")
    assert not (tmp_path / "elsewhere" / "stage1.pt").exists()
    with pytest.raises(SystemExit, match="neither"):
        sweep.import_sfnet(out / "none.tar", tmp_path / "elsewhere")
