"""Ctrl-C / SIGTERM sent to a real training process at known moments.

Each test starts ``python -m experiments.coop_nav`` (tiny sizes) in a
subprocess through ``tests/pause_driver.py``, which hands the host loop an
``on_event`` callback: the process writes a file on reaching the named moment
and, for ``chunk`` and ``save``, waits there until the signal has arrived, so the signal lands while a compiled chunk is computing or an
orbax save is writing, without timing races.  ``compile`` does not wait: the
first chunk's compilation takes seconds (the test runs first in this file, on
an empty compilation cache), and the checks hold wherever the signal lands.

After the signal the process must print the message and exit 130, leaving a
complete checkpoint of the last finished chunk and no orbax temporary
folders; resuming must give the metrics of an uninterrupted run, bit for bit.
A persistent compilation cache shared by the subprocesses keeps this fast.
"""
from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
N_BATCHES = 4
ARGS = ["--n-agents", "2", "--n-rollouts", "2", "--n-episodes", str(2 * N_BATCHES), "--episode-length", "5",
        "--batch-size", "8", "--buffer-size", "100", "--steps-per-update", "4", "--num-updates", "1",
        "--pol-hidden-dim", "8", "--critic-hidden-dim", "8", "--attend-heads", "2",
        "--chunk", "1", "--checkpoint-every", "2", "--no-progress", "--no-plot", "--seeds", "2"]
TIMEOUT = 300
# Their processes must take SIGINT even when the suite was started with it ignored (conftest.py).
pytestmark = pytest.mark.usefixtures("signals_as_at_a_terminal")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("jax_cache")


def environ(cache_dir, **extra):
    env = dict(os.environ)
    env.update(PYTHONPATH=os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])),
               JAX_COMPILATION_CACHE_DIR=str(cache_dir), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", **extra)
    return env


def start(args, env, pause=None) -> subprocess.Popen:
    """``python -m experiments.coop_nav ARGS``; with ``pause=(point, flag_file)`` through ``pause_driver.py``."""
    command = ["-m", "experiments.coop_nav"] if pause is None else [str(REPO / "tests" / "pause_driver.py"), *pause]
    return subprocess.Popen([sys.executable, *command, *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"training process did not end within {TIMEOUT}s\n{err}")
    return proc.returncode, out + err


def the_run_dir(out: Path) -> Path:
    (run_dir,) = list((out / "coop_nav").iterdir())
    return run_dir


def metrics(run_dir: Path) -> list[tuple]:
    if not (run_dir / "metrics.csv").exists():
        return []
    with open(run_dir / "metrics.csv", newline="") as f:
        return sorted(tuple(v for k, v in r.items() if k != "wall_time") for r in csv.DictReader(f))


def checkpoint_steps(run_dir: Path) -> list[int]:
    return sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())


def leftovers(run_dir: Path) -> list[str]:
    return [p.name for p in run_dir.rglob("*") if "orbax-checkpoint-tmp" in p.name]


@pytest.fixture(scope="module")
def uninterrupted(cache_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    rc, log = finish(start(ARGS + ["--out", str(out)], environ(cache_dir)))
    assert rc == 0, log
    return metrics(the_run_dir(out))


@pytest.mark.parametrize("point, sig, expect_step", [
    ("compile", signal.SIGTERM, None),  # first in the file: lands in a real compilation
    ("chunk:3", signal.SIGINT, 3),      # chunk 3 running -> it ends, stop, checkpoint at 3
    ("save:1", signal.SIGTERM, 2),      # the save at batch 2 writing -> it completes, stop
])
def test_signal_stops_with_a_complete_checkpoint_and_resumes_identically(
        point, sig, expect_step, cache_dir, tmp_path, request):
    out, flag = tmp_path / "runs", tmp_path / "paused"
    proc = start(ARGS + ["--out", str(out)], environ(cache_dir), pause=(point, str(flag)))
    deadline = time.time() + TIMEOUT
    while not flag.exists():
        assert proc.poll() is None, f"exited before reaching {point}: {finish(proc)[1]}"
        assert time.time() < deadline, f"never reached {point}"
        time.sleep(0.02)
    proc.send_signal(sig)
    proc.send_signal(sig)  # a second signal (e.g. during the save that follows) changes nothing
    rc, log = finish(proc)
    run_dir = the_run_dir(out)
    assert rc == 130, log
    assert "interrupted; the last checkpoint (batch" in log and "Traceback" not in log, log
    assert leftovers(run_dir) == []
    steps = checkpoint_steps(run_dir)
    done = len(metrics(run_dir)) // 2  # 2 seeds
    # The latest checkpoint is of the last finished chunk: every batch on disk is in it.
    assert steps[-1] == done and 1 <= done <= N_BATCHES, (steps, done)
    if expect_step is not None:
        assert done == expect_step
    if done < N_BATCHES:
        assert "done:" not in log

    rc, log = finish(start(["--resume", str(run_dir), "--no-progress"], environ(cache_dir)))
    assert rc == 0, log
    assert f"resuming {run_dir} at episode {2 * done}" in log
    assert leftovers(run_dir) == []
    assert metrics(run_dir) == request.getfixturevalue("uninterrupted")


def test_signal_while_the_script_imports_stops_before_the_run(cache_dir, tmp_path):
    # The script installs a recording handler before its slow imports; a signal
    # then (simulated right after that point) stops the process before any run
    # folder exists, with the message and exit 130, instead of killing it (143).
    code = ("import os, runpy, signal, sys\n"
            "from experiments._early_signals import install\n"
            "install()\n"
            "os.kill(os.getpid(), signal.SIGTERM)\n"
            f"sys.argv = ['coop_nav'] + {ARGS + ['--out', str(tmp_path / 'runs')]!r}\n"
            "runpy.run_module('experiments.coop_nav', run_name='__main__')\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=environ(cache_dir),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rc, log = finish(proc)
    assert rc == 130, log
    assert "interrupted; no run was started" in log and "Traceback" not in log, log
    assert not (tmp_path / "runs").exists()
