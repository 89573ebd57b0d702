"""Safe loading: nothing the project reads from a user's file can execute code.

* A static scan (``ast``) of every tracked Python file for unsafe loaders and shell use:
  ``pickle``/``cPickle``/``dill``/``joblib``/``marshal``/``shelve`` loads, ``torch.load`` without
  ``weights_only=True``, ``yaml.load``/``load_all`` without a safe loader, ``yaml.unsafe_load``,
  ``yaml.full_load``, ``np.load(allow_pickle=True)``, ``pandas.read_pickle``, ``shell=True``,
  ``os.system``/``os.popen`` and ``eval``/``exec`` of anything. The scanner is itself tested on
  snippets that contain each pattern, so the scan cannot pass by finding nothing.
* Dynamic checks: a checkpoint holding a pickled object whose unpickling would run code is refused
  by ``train.load_checkpoint`` and ``models.layers.load_state`` with a clear error, and the code
  does not run; a YAML config with a Python tag is refused and the tag's constructor does not run.
"""
from __future__ import annotations

import ast
import subprocess
from pathlib import Path

import pytest
import torch
from reliability_support import ROOT

PICKLE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "joblib", "marshal", "shelve", "cloudpickle"}
SAFE_YAML_LOADERS = {"SafeLoader", "CSafeLoader", "BaseLoader", "CBaseLoader"}


def _dotted(node: ast.AST) -> str:
    """'a.b.c' for a Name/Attribute chain, '' otherwise."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return ""


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


def unsafe_calls(source: str, filename: str = "<src>") -> list[str]:
    """Every unsafe loader or shell call in ``source``, as 'file:line: what'."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        last = name.rsplit(".", 1)[-1]
        head = name.split(".", 1)[0]
        where = f"{filename}:{node.lineno}"
        if head in PICKLE_MODULES and last in ("load", "loads", "Unpickler", "open"):
            found.append(f"{where}: {name} (unpickles)")
        if name.endswith("torch.load") and not _is_true(_kw(node, "weights_only")):
            found.append(f"{where}: {name} without weights_only=True")
        if head == "yaml" and last in ("load", "load_all"):
            loader = _kw(node, "Loader")
            if loader is None and len(node.args) > 1:
                loader = node.args[1]
            if loader is None or _dotted(loader).rsplit(".", 1)[-1] not in SAFE_YAML_LOADERS:
                found.append(f"{where}: {name} without a safe Loader")
        if head == "yaml" and last in ("unsafe_load", "unsafe_load_all", "full_load", "full_load_all"):
            found.append(f"{where}: {name}")
        if last == "load" and head in ("np", "numpy") and _is_true(_kw(node, "allow_pickle")):
            found.append(f"{where}: {name}(allow_pickle=True)")
        if last == "read_pickle":
            found.append(f"{where}: {name}")
        if _is_true(_kw(node, "shell")):
            found.append(f"{where}: {name}(shell=True)")
        if name in ("os.system", "os.popen", "eval", "exec"):
            found.append(f"{where}: {name}")
    return found


def project_sources() -> list[Path]:
    """The project's tracked Python files (plus untracked, not ignored ones), this test included."""
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "*.py"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return [ROOT / p for p in out if (ROOT / p).is_file()]


@pytest.mark.parametrize("snippet", [
    "import pickle\npickle.load(open('x', 'rb'))",
    "import pickle\npickle.loads(b'')",
    "import joblib\njoblib.load('m.pkl')",
    "import torch\ntorch.load('c.pt')",
    "import torch\ntorch.load('c.pt', weights_only=False)",
    "import yaml\nyaml.load(open('c.yaml'))",
    "import yaml\nyaml.load(open('c.yaml'), Loader=yaml.Loader)",
    "import yaml\nyaml.load(open('c.yaml'), yaml.UnsafeLoader)",
    "import yaml\nyaml.unsafe_load('a: 1')",
    "import yaml\nyaml.full_load('a: 1')",
    "import numpy as np\nnp.load('a.npz', allow_pickle=True)",
    "import subprocess\nsubprocess.run('ls', shell=True)",
    "import os\nos.system('ls')",
    "eval('1 + 1')",
])
def test_scanner_flags_each_pattern(snippet):
    assert unsafe_calls(snippet), f"the scanner misses {snippet!r}"


@pytest.mark.parametrize("snippet", [
    "import torch\ntorch.load('c.pt', map_location='cpu', weights_only=True)",
    "import yaml\nyaml.safe_load('a: 1')",
    "import yaml\nyaml.load('a: 1', Loader=yaml.SafeLoader)",
    "import numpy as np\nnp.load('a.npz', allow_pickle=False)",
    "import subprocess\nsubprocess.run(['git', 'status'], shell=False)",
    "model.eval()",
])
def test_scanner_accepts_safe_calls(snippet):
    assert not unsafe_calls(snippet)


def test_project_sources_have_no_unsafe_loading():
    files = project_sources()
    assert len(files) > 20 and any(p.name == "train.py" for p in files)
    me = Path(__file__).resolve()
    found = [f for p in files if p.resolve() != me for f in unsafe_calls(p.read_text(), str(p.relative_to(ROOT)))]
    assert not found, "unsafe loading or shell use:\n" + "\n".join(found)


# ----------------------------------------------------------------------------------------------
# dynamic checks


class _Exploit:
    """Unpickling this writes a marker file: proof that a loader executed the file's code."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _malicious_checkpoint(path: Path, marker: Path) -> Path:
    payload = {"models": {"depth": _Exploit(marker)}, "step": 1}
    torch.save(payload, path)  # torch.save pickles the object, its __reduce__ included
    return path


def test_checkpoint_with_code_is_refused(tmp_path):
    import train

    marker = tmp_path / "marker"
    ckpt = _malicious_checkpoint(tmp_path / "evil.pt", marker)
    with pytest.raises(RuntimeError, match=r"evil\.pt cannot be read"):
        train.load_checkpoint(ckpt)
    assert not marker.exists(), "loading the checkpoint executed code from it"
    # The exploit is live: an unsafe load runs it (the one unsafe call of the project, and the
    # reason this file is exempt from the scan above).
    torch.load(ckpt, weights_only=False)
    assert marker.read_text() == "pwned"


def test_state_dict_file_with_code_is_refused(tmp_path):
    from models.layers import load_state

    marker = tmp_path / "marker"
    ckpt = _malicious_checkpoint(tmp_path / "evil.pt", marker)
    with pytest.raises(Exception) as info:
        load_state(torch.nn.Linear(2, 2), ckpt)
    assert not marker.exists(), "load_state executed code from the file"
    assert "weights_only" in str(info.value) or "Unpickl" in type(info.value).__name__ + str(info.value)


def test_yaml_config_with_python_tag_is_refused(tmp_path):
    from configs import load_config

    marker = tmp_path / "marker"
    cfg = tmp_path / "evil.yaml"
    code = f"open({str(marker)!r}, 'w').write('pwned')"
    cfg.write_text(f'name: !!python/object/apply:builtins.exec ["{code}"]\n')
    with pytest.raises(Exception, match="python/object/apply"):
        load_config(cfg)
    assert not marker.exists(), "loading the config executed its Python tag"
    import yaml

    yaml.unsafe_load(cfg.read_text())  # the tag is live: an unsafe loader runs it
    assert marker.read_text() == "pwned"
