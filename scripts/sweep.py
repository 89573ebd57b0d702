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
arguments) and ``sweep.md`` (the table).
"""
from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--parallel", type=int, default=4)
    ap.add_argument("--budget-s", type=float, default=0.0, help="start no job after this many seconds (0 = no limit)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--only", default="", help="comma-separated job names (and what they share) to run")
    a = ap.parse_args(argv)
    jobs = read_jobs(a.jobs)
    if a.only:
        want = set(a.only.split(","))
        share = {j[1] for j in jobs if j[0] in want}
        jobs = [j for j in jobs if j[0] in want or j[0] in share]
    a.runs.mkdir(parents=True, exist_ok=True)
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
            if a.budget_s and time.time() - t0 > a.budget_s:
                status[name] = "not started (budget)"
                return
            t = time.time()
            cmd = [sys.executable, str(ROOT / "train.py"), *args, "--out", str(out), "--set", f"name={name}"]
            if (out / "config.yaml").exists():  # a run cut off by an earlier call's time limit: continue it
                cmd.append("--resume")
            with open(a.runs / f"{name}.log", "w") as log:
                rc = subprocess.call(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
            status[name] = f"rc {rc}, {time.time() - t:.0f} s"
            if rc == 0:
                (out / ".done").touch()
            print(f"[{time.time() - t0:6.0f} s] {name}: {status[name]}", flush=True)
            summary()
        finally:
            done[name].set()

    with ThreadPoolExecutor(a.parallel) as pool:
        list(pool.map(run, jobs))
    print(summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
