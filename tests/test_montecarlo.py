"""Monte-Carlo harness: per-mission scores against an independent recomputation, chunking,
chi-square bounds and sharding over host devices."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import metrics, montecarlo, sim
from jaxslam.ekf import FilterOptions, default_params, init_belief, no_sonar, run_filter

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
