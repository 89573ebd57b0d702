"""scripts/sweep.py's schedule with train.py replaced by a stand-in that records when each job runs: at most
--parallel jobs at once; a job that shares an SF-Net starts only after that job, with its stage1.pt copied in, and
while it waits it holds no slot, so a job that shares nothing runs beside the SF-Net it would otherwise wait behind."""
import threading
import time
from pathlib import Path

import pytest

from test_sweep_files import _sweep_module

pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")  # a job's own error


def _sweep_on(sweep, monkeypatch, cores, fake_call, jobs, runs):
    """sweep.main with --parallel 2 on a machine of ``cores`` cores, train.py replaced by ``fake_call``."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(sweep.os, "cpu_count", lambda: cores)
    monkeypatch.setattr(sweep.subprocess, "call", fake_call)
    monkeypatch.setattr(sweep, "export_sfnet", lambda run, dest: [])
    return sweep.main(["--jobs", str(jobs), "--runs", str(runs), "--parallel", "2"])


def test_a_waiting_job_holds_no_slot_and_at_most_parallel_run(tmp_path, monkeypatch):
    sweep = _sweep_module()
    jobs = tmp_path / "jobs.txt"
    jobs.write_text("sf - --config configs/quick.yaml\n"
                    "a1 sf --config configs/quick.yaml --set seed=1\n"
                    "a2 sf --config configs/quick.yaml --set seed=2\n"
                    "alone - --config configs/quick.yaml --set seed=3\n"
                    "late - --config configs/quick.yaml --set seed=4\n")
    spans, had_sfnet, running, peak, lock = {}, {}, [0], [0], threading.Lock()

    threads = set()

    def fake_call(cmd, cwd, stdout, stderr, env):
        threads.add(env["OMP_NUM_THREADS"])
        out = Path(cmd[cmd.index("--out") + 1])
        name = out.name
        out.mkdir(exist_ok=True)  # as train.py does
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            spans[name] = [time.monotonic(), None]
            had_sfnet[name] = (out / "stage1.pt").exists()
        time.sleep(0.3 if name == "sf" else 0.1)
        if name == "sf":
            (out / "stage1.pt").write_bytes(b"x")
        with lock:
            running[0] -= 1
            spans[name][1] = time.monotonic()
        return 0

    assert _sweep_on(sweep, monkeypatch, 5, fake_call, jobs, tmp_path / "runs") == 0
    assert set(spans) == {"sf", "a1", "a2", "alone", "late"}
    assert peak[0] == 2
    assert threads == {"2"}  # 5 cores over 2 runs side by side
    assert spans["alone"][0] < spans["sf"][1]  # beside the SF-Net, not behind a1 and a2 waiting for it
    for a in ("a1", "a2"):
        assert spans[a][0] >= spans["sf"][1]
    assert had_sfnet == {"sf": False, "a1": True, "a2": True, "alone": False, "late": False}  # copied in first


def test_run_threads_split_the_cores_and_the_environment_wins(tmp_path, monkeypatch):
    sweep = _sweep_module()
    assert [sweep.run_threads(c, p) for c, p in ((16, 10), (16, 4), (2, 2), (2, 1), (1, 8), (3, 0))] == [1, 4, 1, 2, 1, 3]
    jobs = tmp_path / "jobs.txt"
    jobs.write_text("one - --config configs/quick.yaml\n")
    seen = []
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.setattr(sweep.subprocess, "call", lambda cmd, cwd, stdout, stderr, env: seen.append(env["OMP_NUM_THREADS"]) or 1)
    assert sweep.main(["--jobs", str(jobs), "--runs", str(tmp_path / "runs"), "--parallel", "3"]) == 0
    assert seen == ["7"]


def test_an_sfnet_the_rest_wait_for_gets_every_core(tmp_path, monkeypatch):
    """Threads = cores over the runs that can go side by side at a run's start: the SF-Net alone all 4 cores, its
    three dependents 2 each (two run at once; the third starts beside the second, which sleeps longest)."""
    sweep = _sweep_module()
    jobs = tmp_path / "jobs.txt"
    jobs.write_text("sf - --config configs/quick.yaml\n" + "".join(
        f"a{i} sf --config configs/quick.yaml --set seed={i}\n" for i in (1, 2, 3)))
    seen, naps = {}, {"sf": 0.1, "a1": 0.1, "a2": 0.6, "a3": 0.1}

    def fake_call(cmd, cwd, stdout, stderr, env):
        out = Path(cmd[cmd.index("--out") + 1])
        out.mkdir(exist_ok=True)
        seen[out.name] = env["OMP_NUM_THREADS"]
        time.sleep(naps[out.name])
        if out.name == "sf":
            (out / "stage1.pt").write_bytes(b"x")
        return 0

    assert _sweep_on(sweep, monkeypatch, 4, fake_call, jobs, tmp_path / "runs") == 0
    assert seen == {"sf": "4", "a1": "2", "a2": "2", "a3": "2"}
