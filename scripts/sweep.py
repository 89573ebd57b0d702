"""Run many train.py configurations side by side on one machine and print one table of their results.

    python scripts/sweep.py --jobs scripts/sweeps/quick_diagnosis.txt --runs /tmp/sweep [--parallel 8]
        [--budget-s 480] [--out DIR] [--only NAME,NAME]

Jobs file: one job per line, ``NAME SHARE ARGS...`` ('#' starts a comment). ``ARGS`` are train.py's
arguments without ``--out``. ``SHARE`` is ``-`` or the name of an earlier job whose SF-Net this job
reuses: it waits for that job, then copies its ``stage1.pt`` (and ``filter.json``, when there is
one) into its own run folder, so jobs that differ only in stage 3 share one stage 1 and one filter.
A job whose ``metrics.json`` exists is not run again; one that was cut off (its folder holds a
``config.yaml``) resumes from its last checkpoint. No new job starts after ``--budget-s``
seconds; the table covers what finished. ``--out`` receives ``sweep.json`` (every run's metrics and
arguments) and ``sweep.md`` (the table), and, as soon as a job that others share finishes, ``NAME.tar``:
its stage1.pt without the optimizer state (which a finished stage never uses) and its filter.json; a tar over
``PART_BYTES`` comes as ``NAME.tar.00``, ``NAME.tar.01``, ... (a GPU machine returns files of up to 16 MiB).
``--import DIR`` unpacks such ``DIR/NAME.tar`` files (or parts) into the run folders first and counts those
jobs as done, so a sweep on a fresh machine (a GPU machine taken back mid-call) starts from the SF-Nets an
earlier call brought back.

Each run gets ``OMP_NUM_THREADS`` = the machine's cores over the runs that can go side by side when it starts
(at most ``--parallel``: the running ones and those ready to run; at least one thread) unless the environment sets
it: torch's threads of runs side by side otherwise contend for the same cores (two TUM runs on 2 cores: 0.2 stage-3
steps/s each with torch's default, 1.2 with one thread each), and an SF-Net that the rest wait for runs alone
with all of them.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def read_jobs(path: Path) -> list[tuple[str, str, list[str]]]:
    jobs = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = shlex.split(line)
        if len(parts) < 2:
            raise SystemExit(f"error: {path}:{ln}: expected 'NAME SHARE ARGS...', got {line!r}")
        name, share, args = parts[0], parts[1], parts[2:]
        if share != "-" and share not in {j[0] for j in jobs}:
            raise SystemExit(f"error: {path}:{ln}: job {name} shares {share!r}, which no earlier line defines")
        jobs.append((name, share, args))
    return jobs


PART_BYTES = 15 << 20  # an exported tar larger than this is written in parts of this size


def export_sfnet(run: Path, dest: Path, part_bytes: int = PART_BYTES) -> list[Path]:
    """``dest`` (a .tar): ``run``'s stage1.pt without its optimizer state, and its filter.json; over
    ``part_bytes``, in parts ``dest.00``, ``dest.01``, ... of that size instead. Returns the files written."""
    import torch

    ckpt = torch.load(run / "stage1.pt", map_location="cpu", weights_only=True)
    ckpt.pop("optimizer", None)
    for old in (dest, *sfnet_parts(dest)):
        old.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        torch.save(ckpt, Path(tmp) / "stage1.pt")
        whole = Path(tmp) / "whole.tar"
        with tarfile.open(whole, "w") as tar:
            tar.add(Path(tmp) / "stage1.pt", "stage1.pt")
            if (run / "filter.json").exists():
                tar.add(run / "filter.json", "filter.json")
        data = whole.read_bytes()
        chunks = [data] if len(data) <= part_bytes else [data[i:i + part_bytes] for i in range(0, len(data), part_bytes)]
        names = [dest] if len(chunks) == 1 else [dest.with_name(f"{dest.name}.{i:02d}") for i in range(len(chunks))]
        for name, chunk in zip(names, chunks):  # each part whole or not there (written aside, then renamed)
            part = name.with_name(name.name + ".part")
            part.write_bytes(chunk)
            part.replace(name)
    return names


def sfnet_parts(dest: Path) -> list[Path]:
    """The parts ``dest.00``, ``dest.01``, ... of an exported tar, in order, up to the first missing one."""
    parts = []
    while (p := dest.with_name(f"{dest.name}.{len(parts):02d}")).exists():
        parts.append(p)
    return parts


def import_sfnet(src: Path, run: Path) -> None:
    """Unpack an :func:`export_sfnet` file ``src`` (or its parts ``src.00``, ...) into the run folder ``run``
    and mark the job done."""
    parts = [src] if src.exists() else sfnet_parts(src)
    if not parts:
        raise SystemExit(f"error: --import: neither {src} nor {src.name}.00 exists")
    with tempfile.TemporaryDirectory() as tmp:
        whole = Path(tmp) / "whole.tar"
        with open(whole, "wb") as f:
            for p in parts:
                f.write(p.read_bytes())
        try:
            with tarfile.open(whole) as tar:
                names = tar.getnames()
                if "stage1.pt" not in names or not set(names) <= {"stage1.pt", "filter.json"}:
                    raise SystemExit(f"error: --import {src}: expected stage1.pt [and filter.json], got {names}")
                with tempfile.TemporaryDirectory(dir=tmp) as unpacked:  # into the run folder only when whole
                    tar.extractall(unpacked, filter="data")
                    run.mkdir(parents=True, exist_ok=True)
                    for n in names:
                        shutil.move(str(Path(unpacked) / n), run / n)
        except (tarfile.TarError, EOFError) as e:
            raise SystemExit(f"error: --import {src}: not a whole tar ({len(parts)} part(s): {e})") from None
    (run / ".done").touch()


def row(name: str, m: dict) -> dict:
    d, c, p, f = m.get("depth", {}), m.get("depth_constant", {}), m.get("pose", {}), m.get("filter", {})
    return {"run": name, "abs_rel": d.get("abs_rel"), "d1": d.get("d1"), "sq_rel": d.get("sq_rel"), "rms": d.get("rms"),
            "const_abs_rel": c.get("abs_rel"), "const_d1": c.get("d1"), "cv": m.get("depth_cv"),
            "rot_deg": p.get("rot_deg"), "trans_deg": p.get("trans_deg"), "trans_axis": p.get("trans_deg_axis"),
            "rot_gain": p.get("rot_gain"), "rot_still": p.get("rot_deg_still"),
            "sfnet_epe": m.get("flow", {}).get("sfnet", {}).get("all"),
            "filter_p": f.get("precision"), "filter_r": f.get("recall")}


def table(rows: list[dict]) -> str:
    keys = ["abs_rel", "const_abs_rel", "d1", "const_d1", "cv", "rot_deg", "rot_gain", "rot_still", "trans_deg", "trans_axis", "sfnet_epe", "filter_p", "filter_r"]
    out = ["| run | " + " | ".join(keys) + " | AbsRel / const |", "|---" * (len(keys) + 2) + "|"]
    for r in rows:
        vals = ["-" if r[k] is None else f"{r[k]:.3f}" for k in keys]
        ratio = f"{r['abs_rel'] / r['const_abs_rel']:.3f}" if r["abs_rel"] and r["const_abs_rel"] else "-"
        out.append(f"| {r['run']} | " + " | ".join(vals) + f" | {ratio} |")
    return "\n".join(out)


def run_threads(cores: int, parallel: int) -> int:
    """torch's threads per run when ``parallel`` runs share ``cores``."""
    return max(1, cores // max(1, parallel))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--parallel", type=int, default=4)
    ap.add_argument("--budget-s", type=float, default=0.0, help="start no job after this many seconds (0 = no limit)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--only", default="", help="comma-separated job names (and what they share) to run")
    ap.add_argument("--import", dest="imports", type=Path, default=None,
                    help="a folder of NAME.tar files (or NAME.tar.00, ... parts) an earlier --out received: those SF-Nets are not trained again")
    a = ap.parse_args(argv)
    jobs = read_jobs(a.jobs)
    shared = {share for _, share, _ in jobs if share != "-"}  # of the whole file: --only may name one alone
    if a.only:
        want = set(a.only.split(","))
        share = {j[1] for j in jobs if j[0] in want}
        jobs = [j for j in jobs if j[0] in want or j[0] in share]
    a.runs.mkdir(parents=True, exist_ok=True)
    for name in sorted(shared & {j[0] for j in jobs}):
        src = a.imports / f"{name}.tar" if a.imports else None
        if src and (src.exists() or sfnet_parts(src)) and not (a.runs / name / ".done").exists():
            import_sfnet(src, a.runs / name)
            print(f"{name}: stage1.pt and filter.json from {src}", flush=True)
    t0 = time.time()
    done = {name: threading.Event() for name, _, _ in jobs}
    status = {}
    lock = threading.Lock()

    def summary() -> str:
        """The table of every finished run, written to --out each time a run ends (a call cut off
        by its time limit still brings back what finished)."""
        rows, full = [], {}
        for name, _, args in jobs:
            p = a.runs / name / "metrics.json"
            if p.exists():
                m = json.loads(p.read_text())
                full[name] = {"args": args, "status": status.get(name), "metrics": m}
                rows.append(row(name, m))
            else:
                full[name] = {"args": args, "status": status.get(name, "not run")}
        text = table(rows)
        if a.out:
            with lock:
                a.out.mkdir(parents=True, exist_ok=True)
                (a.out / "sweep.json").write_text(json.dumps(full, indent=1))
                (a.out / "sweep.md").write_text(text + "\n")
        return text

    def side_by_side() -> int:
        """The runs that can go at once now: those started or ready to start (what they share is there), at most
        --parallel. A job about to find its results from before counts too: fewer threads, never too many."""
        ready = sum(not done[n].is_set() and (s == "-" or done[s].is_set()) for n, s, _ in jobs)
        return max(1, min(a.parallel, ready))

    def run(job):
        name, share, args = job
        out = a.runs / name
        try:
            if (out / "metrics.json").exists() or (out / ".done").exists():
                status[name] = "done before"
                return
            if share != "-":
                done[share].wait()
                if not (a.runs / share / "stage1.pt").exists():
                    status[name] = f"skipped: {share} has no stage1.pt"
                    return
                out.mkdir(parents=True, exist_ok=True)
                for f in ("stage1.pt", "filter.json"):
                    if (a.runs / share / f).exists():
                        shutil.copy(a.runs / share / f, out / f)
            with slots:  # taken once what it shares is there: a job that waits holds no slot
                if a.budget_s and time.time() - t0 > a.budget_s:
                    status[name] = "not started (budget)"
                    return
                t = time.time()
                cmd = [sys.executable, str(ROOT / "train.py"), *args, "--out", str(out), "--set", f"name={name}"]
                if (out / "config.yaml").exists():  # a run cut off by an earlier call's time limit: continue it
                    cmd.append("--resume")
                env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")
                       or str(run_threads(os.cpu_count() or 1, side_by_side()))}
                with open(a.runs / f"{name}.log", "w") as log:
                    rc = subprocess.call(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
            status[name] = f"rc {rc}, {time.time() - t:.0f} s"
            if rc == 0:
                (out / ".done").touch()
                if name in shared and a.out and (out / "stage1.pt").exists():
                    a.out.mkdir(parents=True, exist_ok=True)
                    export_sfnet(out, a.out / f"{name}.tar")
            print(f"[{time.time() - t0:6.0f} s] {name}: {status[name]}", flush=True)
            summary()
        finally:
            done[name].set()

    slots = threading.Semaphore(a.parallel)  # at most --parallel runs at once, in the order the jobs are ready
    threads = [threading.Thread(target=run, args=(job,)) for job in jobs]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    print(summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
