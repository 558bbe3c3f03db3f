"""Monte-Carlo harness: per-mission scores against an independent recomputation, chunking,
chi-square bounds and sharding over host devices."""

import dataclasses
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
from jaxslam.ekf import FilterOptions, default_params, init_belief, no_sonar, run_filter

ROOT = Path(__file__).resolve().parents[1]
CFG = sim.SimConfig(max_duration=60.0)
N_MAX = 24
STD = (0.1, 0.1, 0.02, 0.05, 0.05)


def sweep(**kw):
    """The three one_loop missions every test here scores."""
    return montecarlo.run_montecarlo(
        default_params(), "one_loop", 3, seed=5, sim_config=CFG, n_max=N_MAX, initial_std=STD, **kw
    )


@pytest.fixture(scope="module")
def result():
    return sweep(chunk=2)


def recompute(i, seed=5):
    """Mission i the long way: simulate, run_filter, score with numpy metrics."""
    key = jax.random.fold_in(jax.random.key(seed), i)
    m = sim.simulate_jit(key, "one_loop", CFG)
    b0 = init_belief(m.initial_pose, jnp.asarray(STD), N_MAX)
    final, out = run_filter(default_params(), b0, m.inputs)
    _, dr = run_filter(
        default_params(), init_belief(m.initial_pose, jnp.asarray(STD), 1), no_sonar(m.inputs)
    )
    truth = np.asarray(m.true_pose)
    nees = metrics.pose_nees(np.asarray(out.pose), np.asarray(out.pose_cov), truth)
    return dict(
        ate=metrics.ate(out.pose[:, :2], truth[:, :2]),
        dr_ate=metrics.ate(dr.pose[:, :2], truth[:, :2]),
        final_error=float(np.linalg.norm(np.asarray(out.pose)[-1, :2] - truth[-1, :2])),
        nees=nees,
        fused=int(final.counts.fused),
        landmarks=int(final.active.sum()),
        nis=float(out.nis_sonar.sum() / max(int(out.dof_sonar.sum()), 1)),
        nis_compass=np.asarray(out.nis_compass),
        dof_compass=np.asarray(out.dof_compass),
        nis_dvl=np.asarray(out.nis_dvl),
        dof_dvl=np.asarray(out.dof_dvl),
    )


def test_capacity_growth_gives_the_full_capacity_results(result, monkeypatch):
    """With a ladder from 6 slots the chunks start small, fill, run again at the next rungs
    and end with the same per-mission scores and sums as the run at N_MAX slots."""
    from jaxslam import capacity

    monkeypatch.setattr(capacity, "FIRST_RUNG", 6)  # rungs 6, 9, 12, 18, 24
    seen, real = [], montecarlo.run_chunk

    class Recorder:
        lower = staticmethod(real.lower)

        def __call__(self, *args, **kw):
            seen.append(kw["program"].n_max)
            return real(*args, **kw)

    monkeypatch.setattr(montecarlo, "run_chunk", Recorder())
    grown = sweep(chunk=2)
    assert seen[0] == 6 and len(set(seen)) >= 2 and max(seen) <= N_MAX
    assert seen == sorted(seen)  # the second chunk starts at the rung the first one needed
    assert max(result.missions["landmarks"]) > 6  # the maps did outgrow the first rung
    for k, v in result.missions.items():
        np.testing.assert_allclose(grown.missions[k], v, rtol=1e-9, atol=1e-12, err_msg=k)
    for name, a, b in zip(result.series._fields, result.series, grown.series, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12, err_msg=name)


def test_study_and_execution_objects_equal_the_keywords_and_misspelt_ones_are_refused(result):
    """Settings passed as Study / Execution run the same study as the same keywords (the same
    compiled chunk), and a keyword that is neither is a TypeError naming it."""
    study = montecarlo.Study(seed=5, sim_config=CFG, n_max=N_MAX, initial_std=STD)
    res = montecarlo.run_montecarlo(
        default_params(), "one_loop", 3, study, montecarlo.Execution(chunk=2)
    )
    for k, v in result.missions.items():
        np.testing.assert_array_equal(res.missions[k], v, err_msg=k)
    with pytest.raises(TypeError, match="'chunks'"):
        montecarlo.run_montecarlo(default_params(), "one_loop", 3, study, chunks=2)


def test_per_mission_scores_match_an_independent_recomputation(result):
    assert result.missions["ate"].shape == (3,)
    nees_sum, sums = 0, {}
    for i in range(3):
        ref = recompute(i)
        m = {k: v[i] for k, v in result.missions.items()}
        assert m["ate"] == pytest.approx(ref["ate"], rel=1e-9)
        assert m["dr_ate"] == pytest.approx(ref["dr_ate"], rel=1e-9)
        assert m["final_error"] == pytest.approx(ref["final_error"], rel=1e-9)
        assert m["nees_mean"] == pytest.approx(ref["nees"].mean(), rel=1e-9)
        assert m["nis_sonar_per_dof"] == pytest.approx(ref["nis"], rel=1e-9)
        assert m["fused"] == ref["fused"] and m["landmarks"] == ref["landmarks"]
        c, v = ref["nis_compass"], ref["nis_dvl"]
        assert m["nis_compass_per_dof"] == pytest.approx(c.sum() / ref["dof_compass"].sum())
        assert m["nis_dvl_per_dof"] == pytest.approx(v.sum() / ref["dof_dvl"].sum())
        nees_sum = nees_sum + ref["nees"]
        sums = {k: sums.get(k, 0) + ref[k] for k in ("nis_compass", "dof_dvl")}
    np.testing.assert_allclose(result.series.nis_compass, sums["nis_compass"], rtol=1e-9)
    np.testing.assert_allclose(result.series.dof_dvl, sums["dof_dvl"])
    np.testing.assert_allclose(result.series.nees, nees_sum, rtol=1e-9)
    np.testing.assert_array_equal(result.series.count, 3)


@pytest.mark.parametrize("batch", ["vmap", "map"])
def test_results_do_not_depend_on_chunking_or_batch_mode(result, batch):
    one = sweep(chunk=3, batch=batch)
    for k in montecarlo.SCALARS:
        np.testing.assert_allclose(one.missions[k], result.missions[k], rtol=1e-12)
    np.testing.assert_allclose(one.series.nees, result.series.nees, rtol=1e-12)


def test_without_compass_and_with_fej(result):
    """compass=False drops every compass reading (none fused, heading drifts more); FEJ runs
    the same missions through the first-estimates filter (a different, finite estimate). The
    compass and initial-error switches are traced: both runs use one compiled chunk."""
    blind = sweep(chunk=3, compass=False)
    programs = montecarlo.run_chunk._cache_size()
    assert np.all(blind.series.dof_compass == 0) and np.all(result.series.dof_compass[1:] >= 0)
    assert result.series.dof_compass.sum() > 0
    assert np.all(blind.series.dof_dvl == result.series.dof_dvl)
    assert not np.allclose(blind.missions["ate"], result.missions["ate"])
    drawn = sweep(chunk=3, initial_error=True)  # filters start from a draw of the prior
    assert montecarlo.run_chunk._cache_size() == programs  # traced flags: the same program
    assert np.all(np.isfinite(drawn.missions["ate"]))
    assert not np.allclose(drawn.missions["dr_ate"], result.missions["dr_ate"])


def test_simulator_noise_levels_are_traced_in_the_monte_carlo_program(result):
    """Missions with other sensor noise (the simulator's traced levels) reuse the compiled
    chunk and score the missions simulate_jit draws with that noise: the dead-reckoning ATE
    of each equals a separate run_filter on the separately simulated mission."""
    programs = montecarlo.run_chunk._cache_size()
    noisy_cfg = dataclasses.replace(CFG, sigma_gyro=0.02, sigma_dvl=0.1)
    noisy = montecarlo.run_montecarlo(
        default_params(), "one_loop", 3, seed=5, sim_config=noisy_cfg, n_max=N_MAX,
        initial_std=STD, chunk=2,
    )  # fmt: skip
    assert montecarlo.run_chunk._cache_size() == programs
    for i in range(3):
        m = sim.simulate_jit(jax.random.fold_in(jax.random.key(5), i), "one_loop", noisy_cfg)
        b0 = init_belief(m.initial_pose, jnp.asarray(STD), 1)
        _, dr = run_filter(default_params(), b0, no_sonar(m.inputs))
        want = metrics.ate(dr.pose[:, :2], np.asarray(m.true_pose)[:, :2])
        assert noisy.missions["dr_ate"][i] == pytest.approx(want, rel=1e-9)
    # ten times the gyro noise: dead reckoning drifts further than with the nominal noise
    assert np.median(noisy.missions["dr_ate"]) > np.median(result.missions["dr_ate"])
    fej = sweep(chunk=3, options=FilterOptions(jacobians="fej"))
    assert np.all(np.isfinite(fej.missions["ate"])) and np.all(fej.missions["status"] == 0)
    assert not np.allclose(fej.series.nees, result.series.nees)


@pytest.mark.parametrize(
    "p, dof, expected",
    # Standard chi-square table values.
    [
        (0.95, 2, 5.991465),
        (0.975, 3, 9.348404),
        (0.025, 3, 0.2157953),
        (0.99, 2, 9.210340),
        (0.975, 300, 349.8745),
        (0.025, 300, 253.9123),
    ],
)
def test_chi2_ppf_matches_tables(p, dof, expected):
    assert montecarlo.chi2_ppf(p, dof) == pytest.approx(expected, rel=2e-6)


def test_summary_bounds_and_quantiles(result):
    s = montecarlo.summarize(result)
    lo, hi = s["nees"]["bounds_95"]
    assert lo == pytest.approx(montecarlo.chi2_ppf(0.025, 9) / 3)
    assert hi == pytest.approx(montecarlo.chi2_ppf(0.975, 9) / 3)
    ate = np.sort(result.missions["ate"])
    assert s["metrics"]["ate"]["median"] == pytest.approx(ate[1])
    assert s["metrics"]["ate"]["mean"] == pytest.approx(ate.mean())
    anees = result.series.nees / 3
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert s["nees"]["fraction_inside"] == pytest.approx(inside)


def test_chunk_size_respects_the_memory_budget():
    per = montecarlo.bytes_per_mission("one_loop", sim.SimConfig(), 64, 8)
    assert montecarlo.chunk_size(10_000, "one_loop", sim.SimConfig(), 64, 8, 10 * per) == 10
    assert montecarlo.chunk_size(10_000, "one_loop", sim.SimConfig(), 64, 8, 10 * per, 4) == 8
    assert montecarlo.chunk_size(3, "one_loop", sim.SimConfig(), 64, 8, 1e12) == 3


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
