"""Registers, spills and shared memory of every Warp kernel, compiled for a GPU that is not here.

Warp generates each module's CUDA source and compiles it with its bundled NVRTC (no GPU or driver
needed) to PTX for ``--arch``; the local ``ptxas -v`` then reports per kernel (float32 and float64
overloads) what decides occupancy: registers per thread, spill stores/loads, static shared memory.
This is how a kernel change is checked for register pressure before it is measured on a GPU.

    PYTHONPATH=. python bench/ptxas_report.py                   # every kernel of kernels/
    PYTHONPATH=. python bench/ptxas_report.py --only cspn_bwd   # kernels whose name contains this

Needs ``ptxas`` (a CUDA toolkit) on PATH; Warp's NVRTC may emit a newer PTX ISA than that ptxas
reads, in which case the ``.version`` line is lowered to the one ptxas names in its refusal (PTX
of one major version differs little; a real incompatibility shows as a ptxas error).
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from cli import ArgumentParser, UserError, entry_point


def modules():
    """The Warp modules of the kernels package, one (name, module) per distinct module."""
    import kernels  # noqa: F401  (imports and declares every op's kernels)
    from kernels import cspn, geometry, losses, photometric, warping
    from kernels._warp import wp

    # The tiled CSPN kernels are built per tile geometry, on first use: build every geometry here.
    built = [k for rows in cspn.TILE_ROWS_CHOICES for k in cspn.tiled_kernels(rows)]
    seen = {}
    for kernel in [obj for mod in (cspn, geometry, losses, photometric, warping) for obj in vars(mod).values()] + built:
        if isinstance(kernel, wp.Kernel):
            seen.setdefault(id(kernel.module), (kernel.module.name, kernel.module))
    return list(seen.values())


def report(module, arch: int, work: Path) -> list[dict]:
    import warp._src.context as ctx
    from warp._src.build import build_cuda

    builder = ctx.ModuleBuilder(module, dict(module.options))
    cu = work / "m.cu"
    cu.write_text(builder.codegen("cuda"))
    ptx = work / "m.ptx"
    build_cuda(str(cu), arch, str(ptx), pch_dir=None, use_precompiled_headers=False)
    text = ptx.read_bytes().replace(b"\0", b"").decode()
    for _ in range(2):
        ptx.write_text(text)
        r = subprocess.run(["ptxas", f"-arch=sm_{arch}", "-v", str(ptx), "-o", str(work / "m.cubin")],
                           capture_output=True, text=True)  # fmt: skip
        # A newer PTX ISA than this ptxas reads: lower the .version line to the one it names, once.
        m = re.search(r"current version is '(\d+\.\d+)'", r.stderr)
        if r.returncode == 0 or not m:
            break
        text = re.sub(r"^\.version \S+", f".version {m.group(1)}", text, count=1, flags=re.M)
    if r.returncode != 0:
        raise RuntimeError(f"ptxas failed on {module.name}: {r.stderr[-2000:]}")
    rows, cur = [], None
    for line in r.stderr.splitlines():
        m = re.search(r"Compiling entry function '(\w+)'", line)
        if m:
            cur = {"kernel": m.group(1).replace("_cuda_kernel_forward", "")}
            rows.append(cur)
        elif cur is not None:
            if m := re.search(r"(\d+) bytes stack frame", line):
                cur["stack"] = int(m.group(1))
            if m := re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", line):
                cur["spill_st"], cur["spill_ld"] = int(m.group(1)), int(m.group(2))
            if m := re.search(r"Used (\d+) registers.*?(\d+) bytes smem", line):
                cur["regs"], cur["smem_static"] = int(m.group(1)), int(m.group(2))
    # Which overload is which: the first float type in the kernel's CUDA signature.
    source = cu.read_text()
    for row in rows:
        sig = source.split(f"void {row['kernel']}_cuda_kernel_forward(", 1)[-1][:2000]
        m = re.search(r"wp::(float32|float64)", sig)
        row["dtype"] = m.group(1) if m else "-"
    return rows


@entry_point
def main(argv=None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", type=int, default=90, help="SM version (90: H100/H200)")
    p.add_argument("--only", default="", help="report only kernels whose name contains this")
    args = p.parse_args(argv)
    if shutil.which("ptxas") is None:
        raise UserError("ptxas is not on PATH; install a CUDA toolkit (its bin/ holds ptxas) or add it to PATH")
    print(f"{'kernel':<44} {'dtype':<8} {'regs':>5} {'stack (B)':>9} {'spill st/ld (B)':>16} {'static smem':>12}")
    with tempfile.TemporaryDirectory() as tmp:
        for name, module in modules():
            for row in report(module, args.arch, Path(tmp)):
                if args.only and args.only not in row["kernel"]:
                    continue
                spill = f"{row.get('spill_st', 0)}/{row.get('spill_ld', 0)}"
                print(f"{row['kernel']:<44} {row['dtype']:<8} {row.get('regs', '?'):>5} {row.get('stack', 0):>9} {spill:>16} "
                      f"{row.get('smem_static', '?'):>12}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
