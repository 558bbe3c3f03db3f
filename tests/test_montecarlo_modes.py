"""Monte-Carlo harness, the sweeps that are not the shared three missions of
tests/test_montecarlo.py: the command line, sharding over devices and processes, gate mode,
the loop detector's scores and bias states (a file of its own so that the two pytest workers
of the Monte-Carlo lane share the work)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import cli, metrics, montecarlo, sim
from jaxslam.contracts import NavModel
from jaxslam.ekf import FilterOptions, default_params, init_belief, run_filter
from tests.test_montecarlo import CFG, STD

ROOT = Path(__file__).resolve().parents[1]


SHARDED = """
import json
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from jaxslam import montecarlo, sim
from jaxslam.ekf import default_params
assert len(jax.devices()) == 2, jax.devices()
cfg = sim.SimConfig(max_duration=30.0)
kw = dict(seed=3, sim_config=cfg, n_max=16, chunk=4)
one = montecarlo.run_montecarlo(default_params(), "no_loop", 5, devices=1, **kw)
two = montecarlo.run_montecarlo(default_params(), "no_loop", 5, devices=2, **kw)
for k in montecarlo.SCALARS:
    np.testing.assert_allclose(two.missions[k], one.missions[k], rtol=1e-12, err_msg=k)
np.testing.assert_allclose(two.series.nees, one.series.nees, rtol=1e-12)
print("RESULT " + json.dumps({"ate": one.missions["ate"].tolist(),
                              "nees": one.series.nees.tolist()}))
"""


def test_cli_montecarlo_writes_summary_missions_and_plots(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"sim": {"max_duration": 30.0}, "filter": {"n_max": 16}}))
    out = tmp_path / "mc"
    rc = cli.main(
        [
            "montecarlo",
            "--scenario",
            "no_loop",
            "--missions",
            "3",
            "--config",
            str(cfg),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["missions"] == 3
    rows = (out / "missions.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("mission,ate,")
    ates = [float(r.split(",")[1]) for r in rows[1:]]
    assert summary["metrics"]["ate"]["median"] == pytest.approx(np.median(ates))
    assert (out / "ate_hist.png").stat().st_size > 0 and (out / "nees.png").stat().st_size > 0


def test_cli_montecarlo_rejects_bad_counts(tmp_path, capsys):
    rc = cli.main(["montecarlo", "--missions", "0", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--missions" in err
    assert not (tmp_path / "x").exists()


WORKER = """
import json, sys
import jax
pid, port = int(sys.argv[1]), sys.argv[2]
from jaxslam import montecarlo
montecarlo.init_distributed(f"127.0.0.1:{port}", 2, pid)
jax.config.update("jax_enable_x64", True)
from jaxslam import sim
from jaxslam.ekf import default_params
assert jax.process_count() == 2 and len(jax.devices()) == 2, jax.devices()
r = montecarlo.run_montecarlo(default_params(), "no_loop", 5, seed=3, n_max=16, chunk=4,
                              sim_config=sim.SimConfig(max_duration=30.0), devices=None)
print("RESULT " + json.dumps({"ate": r.missions["ate"].tolist(),
                              "nees": r.series.nees.tolist()}))
"""


def test_sharded_over_two_devices_and_two_processes_equal_one_device(tmp_path):
    """One process with two host devices: the sweep sharded over both equals it on one; two
    processes joined by jax.distributed (one device each) both see that same sweep."""
    import socket

    # the test process's XLA settings (one thread, the jaxslam emitters: tests/conftest.py)
    # and two host devices
    flags = os.environ.get("XLA_FLAGS", "")
    env = {
        **os.environ,
        "XLA_FLAGS": f"--xla_force_host_platform_device_count=2 {flags}".strip(),
        "PYTHONPATH": str(ROOT),
    }
    proc = subprocess.run(
        [sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    one = json.loads(proc.stdout.split("RESULT ", 1)[1])

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = str(sock.getsockname()[1])
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # one device each, the same XLA settings
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(i), port],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
        outs.append(json.loads(out.split("RESULT ", 1)[1]))
    for o in outs:  # every process sees the whole sweep
        np.testing.assert_allclose(o["ate"], one["ate"], rtol=1e-12)
        np.testing.assert_allclose(o["nees"], one["nees"], rtol=1e-12)


def test_gate_mode_with_nothing_old_equals_monitor_mode():
    """loop_gate with dt2 beyond the mission never holds a fusion back: same scores."""
    from jaxslam import loop_closure

    cfg = sim.SimConfig(max_duration=30.0)
    monitor = montecarlo.run_montecarlo(default_params(), "no_loop", 2, sim_config=cfg, n_max=16)
    gate = loop_closure.default_detector()._replace(dt2=1e9)  # Python float: cast inside
    gated = montecarlo.run_montecarlo(
        default_params(),
        "no_loop",
        2,
        sim_config=cfg,
        n_max=16,
        options=FilterOptions(loop_gate=True),
        detector=gate,
    )
    for key in ("ate", "fused", "new", "pairings_wrong"):
        np.testing.assert_allclose(gated.missions[key], monitor.missions[key], err_msg=key)
    assert np.all(gated.missions["loops_detected"] == 0)


# issue 18 item 5: the harness scores the loop detector of every mission
LOOP_CFG = sim.SimConfig(speed=6.0, dt=0.5, landmark_spacing=40.0, l_min=60.0, r_gt=10.0)
LOOP_DET = dict(dt1=20.0, dt2=40.0, dt3=60.0, dist=5.0, dist_fraction=0.01, anchor_spacing=5.0)


def test_montecarlo_scores_the_loop_detector_of_every_mission_against_a_reference():
    """Per-mission precision/recall/F1 of the five rules (monitor mode) equal an independent
    numpy detector (tests/reference_loops.py) run on the same mission's filter outputs and
    scored by the reference's event scoring against the simulator's loop truth."""
    from jaxslam import loop_closure as lc
    from tests import reference_loops as ref

    det = lc.DetectorParams(**{k: jnp.asarray(v) for k, v in LOOP_DET.items()})
    n_max, seed, tol = 48, 2, 15.0
    ticks = []
    res = montecarlo.run_montecarlo(
        default_params(),
        "one_loop",
        3,
        seed=seed,
        sim_config=LOOP_CFG,
        n_max=n_max,
        initial_std=STD,
        chunk=3,
        detector=det,
        options=FilterOptions(anchor="first"),
        tol=tol,
        progress=lambda done, total, s: ticks.append(done),
    )
    m = res.missions
    assert ticks[-1] == 3
    events_seen = detections_seen = 0
    for i in range(3):
        key = jax.random.fold_in(jax.random.key(seed), i)
        mission = sim.simulate_jit(key, "one_loop", LOOP_CFG)
        b0 = init_belief(mission.initial_pose, jnp.asarray(STD), n_max)
        _, out = run_filter(default_params(), b0, mission.inputs)
        o = jax.tree.map(np.asarray, out)
        dets = ref.detect_reference(
            o.t, o.detect_xy, o.assoc_kind, o.assoc_slot, o.assoc_first_t, o.assoc_first_xy,
            params={**LOOP_DET, "rules": [True] * 5}, anchor="first", n_max=n_max,
        )  # fmt: skip
        events = sim.mission_loop_truth(mission, LOOP_CFG).events
        want = ref.score_reference([d["t"] for d in dets], events, tol)
        assert m["loops_detected"][i] == len(dets)
        assert m["loop_events"][i] == len(events)
        for k in ("tp", "fp", "fn", "precision", "recall", "f1"):
            assert m[f"loop_{k}"][i] == pytest.approx(want[k]), (i, k)
        events_seen += len(events)
        detections_seen += len(dets)
    assert events_seen > 0 and detections_seen > 0  # the case exercises the scoring
    pooled = montecarlo.summarize(res)["loops"]
    tp, fp, fn = (int(np.sum(m[f"loop_{k}"])) for k in ("tp", "fp", "fn"))
    assert (pooled["tp"], pooled["fp"], pooled["fn"]) == (tp, fp, fn)
    assert pooled["precision"] == pytest.approx(tp / max(tp + fp, 1) if tp + fp else 1.0)


def test_montecarlo_reports_progress_inside_a_chunk(monkeypatch):
    """issue 18 item 7: one chunk of several missions reports fractional progress while it
    runs (not only at its end); a chunk below PROGRESS_MIN_STEPS only at its end (its program
    then has no host callback and can be cached)."""
    seen = []
    montecarlo.run_montecarlo(
        default_params(), "no_loop", 2, seed=1, sim_config=CFG, n_max=8, initial_std=STD,
        chunk=2, progress=lambda done, total, s: seen.append(done), progress_seconds=0.0,
    )  # fmt: skip
    assert seen and all(float(d).is_integer() for d in seen) and seen[-1] == 2
    monkeypatch.setattr(montecarlo, "PROGRESS_MIN_STEPS", 0)
    seen = []
    montecarlo.run_montecarlo(
        default_params(), "no_loop", 2, seed=1, sim_config=CFG, n_max=8, initial_std=STD,
        chunk=2, progress=lambda done, total, s: seen.append(done), progress_seconds=0.0,
    )  # fmt: skip
    inside = [d for d in seen if 0 < d < 2]
    assert len(inside) >= 10 and inside == sorted(inside)
    assert seen[-1] == 2


BIAS_CFG = sim.SimConfig(max_duration=60.0, realistic=True)
BIAS_MODEL = NavModel(compass_bias=True, dvl_scale=True, gyro_bias=True)


def _bias_params():
    """The filter's bias noise at the simulator's realistic spec."""
    c = BIAS_CFG
    deg = np.pi / 180
    noise = default_params().noise._replace(
        compass_bias_std=jnp.asarray(c.compass_bias_deg * deg),
        compass_bias_walk=jnp.asarray(c.compass_bias_walk_deg * deg),
        dvl_scale_std=jnp.asarray(c.dvl_scale_std),
        gyro_bias_std=jnp.asarray(c.gyro_bias_deg_s * deg),
        gyro_bias_walk=jnp.asarray(c.gyro_bias_walk_deg_s * deg),
    )
    return default_params()._replace(noise=noise)


def test_montecarlo_with_bias_states_scores_each_bias_against_the_truth():
    """Missions filtered with FilterOptions.model: the belief is built with the model and its
    noise (ATE, NEES as run_filter's), and the final error of each enabled bias state against
    the simulator's truth, with its predicted std, equals numpy's from run_filter's full
    outputs; a state not enabled is NaN; summary.json pools them."""
    params = _bias_params()
    options = FilterOptions(model=BIAS_MODEL)
    res = montecarlo.run_montecarlo(
        params, "one_loop", 2, seed=7, sim_config=BIAS_CFG, n_max=8, initial_std=STD,
        options=options, score_loops=False,
    )  # fmt: skip
    errs = {k: [] for k in ("compass_bias", "dvl_scale", "gyro_bias")}
    for i in range(2):
        m = sim.simulate_jit(jax.random.fold_in(jax.random.key(7), i), "one_loop", BIAS_CFG)
        b0 = init_belief(m.initial_pose, jnp.asarray(STD), 8, model=BIAS_MODEL, noise=params.noise)
        _, out = run_filter(params, b0, m.inputs, options)
        truth = np.asarray(m.true_pose)
        assert res.missions["ate"][i] == pytest.approx(
            metrics.ate(out.pose[:, :2], truth[:, :2]), rel=1e-9
        )
        nees = metrics.pose_nees(np.asarray(out.pose), np.asarray(out.pose_cov), truth)
        assert res.missions["nees_mean"][i] == pytest.approx(nees.mean(), rel=1e-9)
        bias, cov = np.asarray(out.bias)[-1], np.asarray(out.bias_cov)[-1]
        true = {
            "gyro_bias": float(m.gyro_bias[-1]),
            "compass_bias": float(m.compass_bias[-1]),
            "dvl_scale": float(m.dvl_scale) - 1.0,
        }
        for j, name in enumerate(BIAS_MODEL.biases):
            err = bias[j] - true[name]
            assert res.missions[f"{name}_err"][i] == pytest.approx(err, rel=1e-9, abs=1e-15)
            assert res.missions[f"{name}_std"][i] == pytest.approx(np.sqrt(cov[j, j]), rel=1e-9)
            errs[name].append((err, np.sqrt(cov[j, j])))
    assert np.all(np.isnan(res.missions["dvl_misalignment_err"]))
    # the compass bias (2 deg at the start) is estimated better than its prior
    assert np.all(np.abs(res.missions["compass_bias_err"]) < np.radians(2.0))
    s = montecarlo.summarize(res)
    assert set(s["biases"]) == set(errs)
    for name, rows in errs.items():
        e, sd = np.asarray(rows).T
        assert s["biases"][name]["rms_error"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-9)
        assert s["biases"][name]["mean_std"] == pytest.approx(sd.mean(), rel=1e-9)
        assert s["biases"][name]["fraction_within_2sigma"] == np.mean(np.abs(e) <= 2 * sd)


def test_cli_montecarlo_with_a_model_section(tmp_path):
    """``jaxslam montecarlo --config`` with a "model" section runs the bias states with the
    config's noise: the bias columns of missions.csv and summary.json's pooled biases."""
    cfg = tmp_path / "c.json"
    noise = {"compass_bias_std": 0.03, "compass_bias_walk": 0.001}
    body = {
        "sim": {"max_duration": 30.0, "realistic": True},
        "filter": {"n_max": 8},
        "model": {"compass_bias": True},
        "noise": noise,
    }
    cfg.write_text(json.dumps(body))
    out = tmp_path / "mc"
    args = ["montecarlo", "--scenario", "no_loop", "--missions", "2", "--config", str(cfg)]
    assert cli.main([*args, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["biases"]) == {"compass_bias"}
    header, *rows = (out / "missions.csv").read_text().splitlines()
    cols = header.split(",")
    stds = [float(r.split(",")[cols.index("compass_bias_std")]) for r in rows]
    assert 0 < max(stds) < noise["compass_bias_std"]  # the prior's std, shrunk by the updates
    assert summary["biases"]["compass_bias"]["mean_std"] == pytest.approx(np.mean(stds))
    gyro = [r.split(",")[cols.index("gyro_bias_err")] for r in rows]
    assert all(v == "nan" for v in gyro), gyro
