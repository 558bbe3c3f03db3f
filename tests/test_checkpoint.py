"""Nothing lost in long work: ``jaxslam montecarlo`` and ``jaxslam tune`` killed part-way
(SIGINT, SIGKILL) and resumed give the same final result as an uninterrupted run.

Each run is a real subprocess; a shared persistent compilation cache keeps the repeats cheap.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"sim": {"max_duration": 40.0}, "filter": {"n_max": 16}}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = tmp_path_factory.mktemp("jax-cache")
    return {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }


def jaxslam(args, env, cwd):
    return subprocess.run(
        [sys.executable, "-m", "jaxslam", *args],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def _default_sigint() -> None:
    # A shell starts background jobs with SIGINT ignored, and Python keeps an ignored SIGINT
    # ignored: under `make test &` the child would never see the signal (it ran to the end).
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_when(args, env, cwd, ready, sig):
    """Start ``jaxslam args``, send ``sig`` as soon as ``ready()`` holds; return its exit
    status and stderr."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxslam", *args],
        env=env,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )
    deadline = time.monotonic() + 600
    while not ready():
        if proc.poll() is not None or time.monotonic() > deadline:
            out, err = proc.communicate()
            pytest.fail(f"finished before it could be interrupted: {proc.returncode} {err}")
        time.sleep(0.02)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


# many short chunks: however slow the machine is to deliver the signal, the run is still going
MISSIONS = 32
MC = ["montecarlo", "--scenario", "one_loop", "--missions", str(MISSIONS), "--chunk", "1"]
MC += ["--seed", "4"]


@pytest.fixture(scope="module")
def montecarlo_uninterrupted(tmp_path_factory, env):
    d = tmp_path_factory.mktemp("mc-full")
    (d / "small.json").write_text(json.dumps(SMALL))
    r = jaxslam([*MC, "--config", "small.json", "--out", "full"], env, d)
    assert r.returncode == 0, r.stderr
    return d / "full"


def read_missions(out: Path) -> np.ndarray:
    return np.genfromtxt(out / "missions.csv", delimiter=",", names=True)


# issue 18 item 28 (SIGTERM: exit 143; temporaries a kill leaves are removed by the next run).
# SIGINT takes the same handler as SIGTERM (its exit status and one line are checked at every
# stage of start-up in test_issue18_outputs.py).
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_montecarlo_killed_and_resumed_equals_an_uninterrupted_run(
    tmp_path, env, montecarlo_uninterrupted, sig
):
    (tmp_path / "small.json").write_text(json.dumps(SMALL))
    args = [*MC, "--config", "small.json", "--out", "out"]
    checkpoint = tmp_path / ".out.checkpoint.npz"
    status, err = interrupt_when(args, env, tmp_path, checkpoint.exists, sig)
    assert status == (-9 if sig == signal.SIGKILL else 128 + sig), (status, err)
    if sig != signal.SIGKILL:
        last = err.strip().splitlines()[-1]  # after the progress lines: one line, no traceback
        assert last.startswith("jaxslam: interrupted") and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()  # nothing half-written
    with np.load(checkpoint) as z:
        assert 1 <= int(z["done"]) < MISSIONS  # interrupted part-way, progress kept

    again = jaxslam(args, env, tmp_path)  # without --resume: refused, checkpoint kept
    assert again.returncode == 2 and "--resume" in again.stderr and checkpoint.exists()
    hidden = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("."))
    assert hidden == [checkpoint.name]  # no temporary left behind, even after SIGKILL
    other = jaxslam([*args[:-2], "--seed", "5", "--out", "out", "--resume"], env, tmp_path)
    assert other.returncode == 2 and "other settings" in other.stderr

    resumed = jaxslam([*args, "--resume"], env, tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert not checkpoint.exists()
    full, part = read_missions(montecarlo_uninterrupted), read_missions(tmp_path / "out")
    for name in full.dtype.names:
        np.testing.assert_array_equal(part[name], full[name], err_msg=name)
    a = json.loads((montecarlo_uninterrupted / "summary.json").read_text())
    b = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert a["nees"] == b["nees"] and a["nis_compass"] == b["nis_compass"]


TUNE = [
    "tune",
    "--scenario",
    "one_loop",
    "--missions",
    "2",
    "--test-missions",
    "2",
    "--candidates",
    "64",
    "--method",
    "grad",
    "--steps",
    "6",
    "--starts",
    "2",
    "--n-max",
    "16",
]


def strip_timings(report: dict) -> dict:
    return {k: v for k, v in report.items() if "seconds" not in k and k != "history_seconds"}


@pytest.mark.parametrize("sig", [signal.SIGKILL], ids=["SIGKILL"])
def test_tune_killed_and_resumed_equals_an_uninterrupted_run(tmp_path, env, sig):
    (tmp_path / "small.json").write_text(json.dumps({"sim": {"max_duration": 40.0}}))
    base = [*TUNE, "--config", "small.json"]
    full = jaxslam([*base, "--out", "full.json"], env, tmp_path)
    assert full.returncode == 0, full.stderr

    state = tmp_path / "cut.json.work" / "state.json"
    status, err = interrupt_when([*base, "--out", "cut.json"], env, tmp_path, state.exists, sig)
    assert status == -9, err
    assert not (tmp_path / "cut.json").exists()
    resumed = jaxslam([*base, "--out", "cut.json", "--resume"], env, tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stderr

    assert json.loads((tmp_path / "cut.json").read_text()) == json.loads(
        (tmp_path / "full.json").read_text()
    )
    a = json.loads((tmp_path / "full.report.json").read_text())
    b = json.loads((tmp_path / "cut.report.json").read_text())
    assert a["history"]["score"] == b["history"]["score"]
    assert a["tuned"] == b["tuned"] and a["test"] == b["test"]
