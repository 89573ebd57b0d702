"""``pip install .`` (not editable) gives a working install under one name, ``movingindoor``.

The wheel maps the checkout's kernels/, models/, data/, configs/, training/, evaluation/, train.py, eval.py, cli.py into
``movingindoor/`` and rewrites their absolute imports (setup.py, ``BuildPy``). The install test builds
and installs a copy of the checkout into a fresh virtual environment, offline: the dependencies are
this interpreter's, made visible through a ``.pth`` file, and pip and setuptools come from there too.
It then runs that environment's python outside the checkout, with no PYTHONPATH.
"""
from __future__ import annotations

import ast
import importlib.util
import json
import os
import shutil
import site
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT_NAMES = ("kernels", "models", "data", "configs", "training", "evaluation", "train", "eval", "cli")


def _setup_module():
    spec = importlib.util.spec_from_file_location("movingindoor_setup", ROOT / "setup.py")
    mod = importlib.util.module_from_spec(spec)
    with warnings.catch_warnings():  # setuptools imported after distutils, which the build itself never does
        warnings.filterwarnings("ignore", "Setuptools is replacing distutils")
        spec.loader.exec_module(mod)  # setup() runs only as __main__
    return mod


REWRITES = [
    ("from kernels.cspn import cspn_propagate\n", "from movingindoor.kernels.cspn import cspn_propagate\n"),
    ("from data import synthetic\n", "from movingindoor.data import synthetic\n"),
    ("from cli import (\n    UserError,\n)\n", "from movingindoor.cli import (\n    UserError,\n)\n"),
    ("import kernels.reference as ref\n", "import movingindoor.kernels.reference as ref\n"),
    ("import kernels\n", "from movingindoor import kernels\n"),
    ("import eval as evaluate\n", "from movingindoor import eval as evaluate\n"),
    ("import kernels.reference\n", "import movingindoor.kernels.reference; from movingindoor import kernels\n"),
    ("import os, train as T  # noqa\n", "import os; from movingindoor import train as T  # noqa\n"),
    ("def f():\n    x = 'é'; import models.layers as L\n", "def f():\n    x = 'é'; import movingindoor.models.layers as L\n"),
    # left alone: other packages, relative imports, strings and comments, look-alike names
    ("import kernels_other\nfrom .warping import w\nfrom torch.utils import data\n", None),
    ("s = 'from kernels import x'  # import kernels\nimport dataclasses\n", None),
]


@pytest.mark.parametrize("source, expected", REWRITES)
def test_rewrite_imports(source, expected):
    rewrite = _setup_module().rewrite_imports
    out = rewrite(source.encode()).decode()
    assert out == (source if expected is None else expected)
    assert out.count("\n") == source.count("\n"), "line numbers must stay those of the checkout"
    assert rewrite(out.encode()).decode() == out, "rewriting twice changes nothing"


def test_rewrite_refuses_a_multiline_bare_import():
    with pytest.raises(SyntaxError, match="one line"):
        _setup_module().rewrite_imports(b"import os, \\\n    kernels\n")


CHECK = r"""
import importlib.metadata, json, sys, sysconfig
from pathlib import Path
import torch

root, site_dir = Path(sys.argv[1]), Path(sysconfig.get_path("purelib")).resolve()
assert not any(Path(p or ".").resolve() == root for p in sys.path), sys.path

import movingindoor.kernels as K
assert Path(K.__file__).resolve().is_relative_to(site_dir), K.__file__
image = torch.rand(2, 3, 5, 7, dtype=torch.float64)
flow = torch.zeros(2, 2, 5, 7, dtype=torch.float64)
warped, valid = K.bilinear_warp(image, flow)
assert torch.equal(warped, image) and torch.equal(valid, torch.ones_like(valid)), "zero flow: the image"
flow[:, 0] = 1.0  # one pixel right: column x samples x + 1, the last column falls outside
warped, valid = K.bilinear_warp(image, flow)
assert torch.equal(warped[..., :-1], image[..., 1:]) and not warped[..., -1].any()
assert valid[..., :-1].eq(1).all() and not valid[..., -1].any()

import movingindoor.train, movingindoor.eval
from movingindoor.configs import CONFIG_DIR, load_config
assert load_config(CONFIG_DIR / "quick.yaml").data.dataset == "synthetic"
leaked = set(sys.argv[2:]) & set(sys.modules)
assert not leaked, f"imported under a top-level name: {leaked}"
scripts = {e.name: e.load() for e in importlib.metadata.entry_points(group="console_scripts")
           if e.name.startswith("movingindoor-")}
print(json.dumps({"site": str(site_dir), "top": sorted(p.name for p in site_dir.iterdir()),
                  "scripts": sorted(scripts)}))
"""


def _run(cmd, cwd, env):
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    what = " ".join(str(c) for c in cmd[:4] if "\n" not in str(c))  # (not the CHECK script)
    assert res.returncode == 0, f"{what} ... failed, status {res.returncode}:\n{res.stdout[-4000:]}\n{res.stderr[-4000:]}"
    return res.stdout


def test_pip_install_is_one_package(tmp_path):
    deps = [p for p in site.getsitepackages() if Path(p, "torch").is_dir()]
    assert deps, f"torch's site-packages not found among {site.getsitepackages()}"
    for module in ("pip", "setuptools"):  # (looked for, not imported: importing setuptools here warns)
        if not any(Path(p, module, "__init__.py").is_file() for p in deps):
            pytest.skip(f"{module} is not installed beside torch in {deps} (scripts/env.sh installs it)")

    # A copy of the checkout, so that the build's build/ and egg-info stay out of it.
    src = tmp_path / "src"
    junk = (".git", ".venv", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".hypothesis", "runs", "results")
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*junk))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(PYTHONNOUSERSITE="1", PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INPUT="1")

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path, env)
    python = venv / "bin" / "python"
    site_dir = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp_path, env).strip())
    # Plain path lines (no site.addsitedir): the editable install's finder in there stays inactive.
    (site_dir / "_movingindoor_test_deps.pth").write_text("".join(f"{p}\n" for p in deps))
    # --ignore-installed: the .venv's own (editable) movingindoor, seen through the .pth, is left alone.
    _run([python, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index", "--no-cache-dir",
          "--ignore-installed", src],
         tmp_path, env)

    out = json.loads(_run([python, "-c", CHECK, ROOT, *PROJECT_NAMES], tmp_path, env).splitlines()[-1])
    assert Path(out["site"]) == site_dir.resolve()
    clobbered = {n for n in PROJECT_NAMES for f in (n, f"{n}.py") if f in out["top"]}
    assert not clobbered, f"top-level names in site-packages: {clobbered} (all: {out['top']})"
    assert "movingindoor" in out["top"]
    assert {"movingindoor-train", "movingindoor-eval"} <= set(out["scripts"]), out["scripts"]
    assert (venv / "bin" / "movingindoor-train").is_file()
    installed = site_dir / "movingindoor"
    assert (installed / "configs" / "ablation" / "1_rgb_rposenet_nofilter.yaml").is_file()
    for py in installed.rglob("*.py"):  # every project import was rewritten
        for node in ast.walk(ast.parse(py.read_bytes())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            left = [n for n in names if n.split(".")[0] in PROJECT_NAMES]
            assert not left, f"{py.relative_to(site_dir)}:{node.lineno} imports {left}"
