"""jaxslam.xla_setup: the XLA flags of the processes jaxslam owns are added only where the user
left them unset and the installed XLA knows them, and they change no result."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from jaxslam import xla_setup

ROOT = Path(__file__).resolve().parents[1]


def test_xla_knows_its_own_flags_and_not_an_invented_one():
    assert xla_setup.xla_knows("xla_cpu_multi_thread_eigen")  # a flag every XLA has had
    assert not xla_setup.xla_knows("xla_cpu_no_such_flag_" + "qzx")


def test_configure_adds_known_flags_and_keeps_the_users():
    env = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false"}
    added = xla_setup.configure(env)
    assert added == [f"--{k}={v}" for k, v in xla_setup.FLAGS.items() if xla_setup.xla_knows(k)]
    assert env["XLA_FLAGS"].split() == [*added, "--xla_cpu_multi_thread_eigen=false"]
    # the user's own value of the flag wins, and nothing is added twice
    mine = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert xla_setup.configure(mine) == []
    assert mine["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
    assert xla_setup.configure(env) == [] and env["XLA_FLAGS"].count("fusion_emitters") <= 1
    for job in sorted(xla_setup.RUNTIME_BOUND):  # run-bound jobs keep XLA's defaults
        assert xla_setup.configure({}, job=job) == []
    assert xla_setup.configure({}, job="run") == added
    off = {"JAXSLAM_XLA_FLAGS": "off"}
    assert xla_setup.configure(off) == [] and "XLA_FLAGS" not in off


_DEVICES = """
import sys
sys.path.insert(0, {root!r})
from jaxslam import xla_setup
xla_setup.FLAGS = {{"xla_force_host_platform_device_count": "3"}}  # a flag one can observe
xla_setup.configure()
import jax
print(len(jax.devices()))
"""


def test_the_flags_go_before_a_word_that_would_hide_them():
    """XLA reads no flag after a word that is not one: the added flags come first, so they take
    effect (here a device-count flag in their place: 3 devices, not 1) even when the user's
    XLA_FLAGS ends with such a word."""
    env = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
    added = xla_setup.configure(env)
    assert env["XLA_FLAGS"].split()[: len(added)] == added
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSLAM_XLA_FLAGS")}
    done = subprocess.run(
        [sys.executable, "-c", _DEVICES.format(root=str(ROOT))],
        env={**base, "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false threads=1"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[-1] == "3"


def test_a_flag_the_installed_xla_does_not_know_is_never_added(monkeypatch):
    monkeypatch.setattr(xla_setup, "FLAGS", {"xla_cpu_no_such_flag_qzx": "true"})
    env = {}
    assert xla_setup.configure(env) == [] and "XLA_FLAGS" not in env


def test_too_late_once_the_backend_has_started(monkeypatch):
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()  # this process's backend is up (conftest set its flags)
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.delenv("JAXSLAM_XLA_FLAGS", raising=False)
    assert xla_setup.configure() == [] and os.environ["XLA_FLAGS"] == ""


_RUN = """
import json, sys
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, {root!r})
from jaxslam import xla_setup
added = xla_setup.configure() if sys.argv[1] == "on" else []
from jaxslam import ekf
from jaxslam.contracts import FilterOptions
from tests import missions
ms = missions.random_mission(seed=4, steps=40)
b0 = ekf.init_belief(ms["x0"], np.sqrt(np.diag(ms["P0"])), 8)
final, out = ekf.run_filter(ekf.default_params(), b0, missions.to_inputs(ms),
                            FilterOptions(association="jcbb"))
print(json.dumps({{"added": added, "mean": np.asarray(final.mean).tolist(),
                  "cov": np.asarray(final.cov).tolist(), "loglik": float(out.loglik.sum())}}))
"""


def test_the_flags_change_no_result():
    """The same JCBB run in a process with the flags and in one without: the same map and
    covariance to rounding (the emitters differ in code, not in arithmetic)."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXSLAM_XLA_FLAGS")}
    env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    code = _RUN.format(root=str(ROOT))
    runs = {}
    for mode in ("on", "off"):
        done = subprocess.run(
            [sys.executable, "-c", code, mode], env=env, capture_output=True, text=True, timeout=300
        )
        assert done.returncode == 0, done.stderr[-2000:]
        runs[mode] = json.loads(done.stdout.strip().splitlines()[-1])
    expected = [f"--{k}={v}" for k, v in xla_setup.FLAGS.items() if xla_setup.xla_knows(k)]
    assert runs["on"]["added"] == expected and runs["off"]["added"] == []
    for key in ("mean", "cov"):
        np.testing.assert_allclose(runs["on"][key], runs["off"][key], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(runs["on"]["loglik"], runs["off"]["loglik"], rtol=1e-10)
