"""Build script: installs the checkout's top-level folders under one name, ``movingindoor``.

In the repository the project is flat (``kernels/``, ``models/``, ``data/``, ``configs/``, ``train.py``,
``eval.py``, ``cli.py``) and its modules import each other absolutely (``from kernels.cspn import ...``),
which works from a checkout. Installed as they are, these would be top-level packages named ``kernels``,
``models``, ``data`` ... in a user's site-packages, where they clobber other distributions (``kernels``
is one on PyPI). So the wheel maps them into ``movingindoor/`` (``package_dir``) and :class:`BuildPy`
rewrites the project's own absolute imports in the copies it builds (the checkout is never modified):

    from kernels.cspn import x       ->  from movingindoor.kernels.cspn import x
    import kernels.reference as ref  ->  import movingindoor.kernels.reference as ref
    import kernels                   ->  from movingindoor import kernels
    import kernels.reference         ->  import movingindoor.kernels.reference; from movingindoor import kernels

Only ``import`` statements of the seven project names are touched (found with ``ast``, edited in place
on their own lines, so tracebacks keep the checkout's line numbers); strings, comments, relative imports
and other packages' imports are left as they are. No ``sys.modules`` aliasing at run time, which would
still shadow another ``kernels``. Every module and subpackage under the folders is mapped and rewritten,
new ones included. ``pip install -e .`` maps the folders without rewriting: it is for working in the
checkout, where ``import kernels`` resolves. ``tests/test_packaging.py`` builds, installs and uses a wheel.
"""
from __future__ import annotations

import ast
import os
import shutil

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

NAME = "movingindoor"
FOLDERS = ("kernels", "models", "data", "configs", "training", "evaluation")  # become movingindoor.<folder> (with subpackages)
MODULES = ("train", "eval", "cli")  # become movingindoor.<module>
OURS = frozenset(FOLDERS + MODULES)

INIT = b'''"""movingindoor: Moving Indoor (ICCV 2019), unsupervised video depth learning.

The op library is :mod:`movingindoor.kernels`; training and evaluation are :mod:`movingindoor.train`
and :mod:`movingindoor.eval` (commands ``movingindoor-train``, ``movingindoor-eval``).
"""
'''


def rewrite_imports(source: bytes, filename: str = "<source>") -> bytes:
    """``source`` with its absolute imports of the project's top-level names moved under ``movingindoor``.

    Works on bytes because ``ast`` column offsets count UTF-8 bytes. Idempotent: an already rewritten
    import names ``movingindoor`` first and is not touched again.
    """
    tree = ast.parse(source, filename)
    starts = [0]  # byte offset of each line
    for line in source.splitlines(keepends=True):
        starts.append(starts[-1] + len(line))
    edits: list[tuple[int, int, bytes]] = []  # (begin, end, replacement)
    for node in ast.walk(tree):
        begin = starts[getattr(node, "lineno", 1) - 1] + getattr(node, "col_offset", 0)
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] in OURS:
            # "from <module> import ...": prefix the module name, which follows "from" and whitespace.
            name = source.index(node.module.encode(), begin + len(b"from"))
            edits.append((name, name, f"{NAME}.".encode()))
        elif isinstance(node, ast.Import) and any(a.name.split(".")[0] in OURS for a in node.names):
            if node.end_lineno != node.lineno:
                raise SyntaxError(f"{filename}:{node.lineno}: put this import of a project module on one line")
            parts = []
            for a in node.names:
                top, dotted, alias = a.name.split(".")[0], "." in a.name, f" as {a.asname}" if a.asname else ""
                if top not in OURS:
                    parts.append(f"import {a.name}{alias}")
                elif dotted:  # "import kernels.x [as y]": bind y, or bind "kernels" with x loaded
                    parts.append(f"import {NAME}.{a.name}{alias}")
                    if not alias:
                        parts.append(f"from {NAME} import {top}")
                else:  # "import kernels [as y]" binds the package itself
                    parts.append(f"from {NAME} import {a.name}{alias}")
            end = starts[node.end_lineno - 1] + node.end_col_offset
            edits.append((begin, end, "; ".join(parts).encode()))
    for begin, end, text in sorted(edits, reverse=True):
        source = source[:begin] + text + source[end:]
    return source


class BuildPy(build_py):
    """``build_py`` that rewrites the built copies' imports and writes ``movingindoor/__init__.py``."""

    def check_package(self, package, package_dir):
        # movingindoor/ has no folder of its own (package_dir maps it to the checkout's root for
        # train.py, eval.py, cli.py): its __init__.py is written by run(), so don't warn it is missing.
        return None if package == NAME else super().check_package(package, package_dir)

    def build_module(self, module, module_file, package):
        outfile, copied = super().build_module(module, module_file, package)
        with open(outfile, "rb") as f:
            source = f.read()
        new = rewrite_imports(source, module_file)
        if new != source:
            with open(outfile, "wb") as f:
                f.write(new)
        return outfile, copied

    def run(self):
        if not self.editable_mode:
            # The wheel takes all of build_lib: a module deleted or moved in the checkout since an
            # earlier build must not survive there.
            shutil.rmtree(os.path.join(self.build_lib, NAME), ignore_errors=True)
        super().run()
        if not self.editable_mode:
            with open(self._init_path(), "wb") as f:
                f.write(INIT)

    def get_outputs(self, include_bytecode=True):
        outputs = super().get_outputs(include_bytecode)
        return outputs if self.editable_mode else [*outputs, self._init_path()]

    def _init_path(self) -> str:
        return os.path.join(self.build_lib, NAME, "__init__.py")


if __name__ == "__main__":  # (setuptools runs it so; tests import rewrite_imports without building)
    setup(
        packages=[f"{NAME}.{p}" for folder in FOLDERS for p in find_packages(include=[folder, f"{folder}.*"])],
        package_dir={NAME: ".", **{f"{NAME}.{folder}": folder for folder in FOLDERS}},
        py_modules=[f"{NAME}.{m}" for m in MODULES],
        package_data={f"{NAME}.configs": ["*.yaml", "**/*.yaml"]},
        cmdclass={"build_py": BuildPy},
    )
