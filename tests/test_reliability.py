"""Reliability: outliers rejected by the gates, a burst of clutter handled within capacity
and reported, long runs in float64 and float32 numerically healthy."""

from __future__ import annotations

import importlib.util
import math
import statistics
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import ekf as F
from jaxslam.contracts import Assoc, step_inputs
from jaxslam.ekf import RESULTS

ROOT = Path(__file__).resolve().parents[1]
R_RANGE, R_BEARING = 0.5, math.radians(1.0)


def one_landmark_belief(n_max=4, dtype=jnp.float64):
    """A vehicle at the origin heading east, one landmark 10 m ahead, both well known."""
    b = F.init_belief(np.array([0.0, 0.0, 0.0, 1.0, 0.0]), np.full(5, 0.05), n_max, dtype)
    cov = b.cov.at[5:7, 5:7].set(np.eye(2) * 0.2**2)
    return b._replace(
        mean=b.mean.at[5:7].set([10.0, 0.0]),
        cov=cov,
        active=b.active.at[0].set(True),
        label=b.label.at[0].set(0),
        uid=b.uid.at[0].set(0),
        obs_count=b.obs_count.at[0].set(5),
    )


def sonar_step(returns, m=None, ids=None):
    returns = np.asarray(returns, float).reshape(-1, 2)
    m = m or len(returns)
    z = np.zeros((m, 2))
    z[: len(returns)] = returns
    valid = np.arange(m) < len(returns)
    sid = np.full(m, -1) if ids is None else np.asarray(ids)
    return step_inputs(jnp.asarray(0.0), None, sonar=z, sonar_valid=valid, sonar_id=sid)


def mahalanobis_reference(belief, z):
    """D^2 of a return against landmark 0, dense numpy with hand-derived Jacobians."""
    x, y, phi = (float(v) for v in np.asarray(belief.mean[:3]))
    lx, ly = (float(v) for v in np.asarray(belief.mean[5:7]))
    dx, dy = lx - x, ly - y
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    h = np.zeros((2, 7))
    h[0, [0, 1, 5, 6]] = [-dx / r, -dy / r, dx / r, dy / r]
    h[1, [0, 1, 2, 5, 6]] = [dy / q, -dx / q, -1.0, -dy / q, dx / q]
    p = np.asarray(belief.cov)[:7, :7]
    s = h @ p @ h.T + np.diag([R_RANGE**2, R_BEARING**2])
    nu = np.array([z[0] - r, math.remainder(z[1] - (math.atan2(dy, dx) - phi), 2 * math.pi)])
    return float(nu @ np.linalg.solve(s, nu))


@pytest.mark.parametrize("method", ["nn", "icnn", "jcbb"])
@pytest.mark.parametrize("sigmas, fused", [(1.0, True), (10.0, False)])
def test_a_far_sonar_return_is_not_fused(method, sigmas, fused):
    """A return off by `sigmas` standard deviations of its innovation in range: fused at 1
    sigma, never fused at 10 (D^2 far beyond the gate; it may start a tentative landmark)."""
    b = one_landmark_belief()
    s_rr = float(np.asarray(b.cov)[0, 0] + np.asarray(b.cov)[5, 5]) + R_RANGE**2
    z = np.array([10.0 + sigmas * math.sqrt(s_rr), 0.0])
    d2 = mahalanobis_reference(b, z)
    gate = -2.0 * math.log(1.0 - 0.99)  # chi2_2(0.99)
    assert (d2 < gate) == fused
    _, out = F.step(F.default_params(), b, sonar_step([z]), association=method)
    kind = int(out.assoc_kind[0])
    if fused:
        assert kind == Assoc.FUSED and int(out.assoc_slot[0]) == 0
    else:
        assert kind != Assoc.FUSED and int(out.assoc_slot[0]) != 0


def test_dvl_and_compass_spikes_are_gated_and_normal_readings_are_not():
    """Each sensor's own NIS against chi2(1 - 1e-6): the reference values from
    statistics.NormalDist (1 dof) and the exponential law (2 dof)."""
    b = one_landmark_belief()
    params = F.default_params()._replace(nav_gate_prob=jnp.asarray(1.0 - 1e-6))
    p = np.asarray(b.cov)
    s_phi = p[2, 2] + float(params.noise.r_heading) ** 2
    s_v = p[3:5, 3:5] + np.diag(np.asarray(params.noise.r_vel) ** 2)
    gate1 = statistics.NormalDist().inv_cdf(0.5 * (1 + (1 - 1e-6))) ** 2
    gate2 = -2.0 * math.log(1e-6)
    for sig, rejected in ((3.0, False), (10.0, True)):
        inp = sonar_step(np.zeros((0, 2)), m=1)._replace(
            compass=jnp.asarray(sig * math.sqrt(s_phi)),
            compass_count=jnp.asarray(1, jnp.int32),
            dvl=jnp.asarray([1.0 + sig * math.sqrt(s_v[0, 0]), 0.0]),
            dvl_count=jnp.asarray(1, jnp.int32),
        )
        nb, out = F.step(params, b, inp)
        assert float(out.nis_compass if not rejected else 0.0) == pytest.approx(
            0.0 if rejected else sig**2, rel=1e-9
        )
        assert (sig**2 > gate1) == rejected and (sig**2 > gate2) == rejected
        assert int(nb.counts.nav_rejected) == (2 if rejected else 0)
        assert int(out.dof_compass) == (0 if rejected else 1)
        assert int(out.dof_dvl) == (0 if rejected else 2)
        moved = not np.allclose(np.asarray(nb.mean[2:5]), np.asarray(b.mean[2:5]))
        assert moved != rejected


def test_a_burst_of_100_clutter_returns_stays_within_capacity_and_is_reported():
    """100 returns in one scan, 1 of the known landmark and 99 clutter scattered far from it:
    the one is fused, the clutter fills the free landmark slots, the rest is reported as
    map_full (count and status bit), nothing non-finite enters the belief."""
    rng = np.random.default_rng(0)
    b = one_landmark_belief(n_max=16)
    clutter = np.column_stack([rng.uniform(20, 60, 99), rng.uniform(-1.0, 1.0, 99)])
    z = np.vstack([[10.0, 0.0], clutter])
    for method in ("nn", "icnn", "jcbb"):
        nb, out = F.step(F.default_params(), b, sonar_step(z, m=128), association=method)
        kind = np.asarray(out.assoc_kind)[:100]
        assert kind[0] == Assoc.FUSED and int(np.sum(kind == Assoc.FUSED)) == 1, method
        placed = int(np.sum(kind == Assoc.NEW))
        overflow = int(np.sum(kind == Assoc.MAP_FULL))
        assert placed == 15  # every free slot
        assert overflow == int(nb.counts.landmark_overflow) > 0
        assert (
            placed
            + overflow
            + int(np.sum(kind == Assoc.FUSED))
            + int(np.sum(kind == Assoc.REJECTED))
            == 100
        )
        assert int(nb.status) & RESULTS.LANDMARK_OVERFLOW
        assert bool(np.all(np.isfinite(np.asarray(nb.cov))))
        assert bool(np.asarray(nb.active).all())


def test_returns_beyond_the_step_capacity_are_counted_by_the_gridder():
    from jaxslam import grid
    from jaxslam.logs import MissionLog

    t = np.arange(0, 2.0, 0.1)
    burst = np.full(100, 1.0)
    log = MissionLog(
        name="burst",
        meta={},
        initial_pose=np.zeros(3),
        imu={"t": t, "ax": 0 * t, "ay": 0 * t, "wz": 0 * t},
        compass=None,
        dvl=None,
        sonar={"t": burst, "range": np.linspace(5, 30, 100), "bearing": np.zeros(100)},
        groundtruth=None,
        landmarks=None,
        loops_gt=None,
    )
    inputs, info = grid.grid_log(log, dt=0.1, m_max=64)
    assert int(np.sum(np.asarray(inputs.sonar_overflow))) == 36
    assert int(np.sum(np.asarray(inputs.sonar_valid))) == 64
    b0 = F.init_belief(np.zeros(5), np.full(5, 0.1), 128)
    final, _ = F.run_filter(F.default_params(), b0, inputs)
    assert int(final.counts.return_overflow) == 36
    assert int(final.status) & RESULTS.RETURN_OVERFLOW


def load_numerics():
    sys.path.insert(0, str(ROOT / "experiments"))  # its skeleton, experiments/common.py
    spec = importlib.util.spec_from_file_location("numerics", ROOT / "experiments/numerics.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_long_run_in_float64_and_float32_stays_symmetric_positive_definite_and_agrees():
    """The 10^6-step experiment at 4 x 10^4 steps (its full size is a benchmark, not a test):
    bounds stated in docs/reliability.md."""
    numerics = load_numerics()
    res = numerics.run(steps=40_000, chunk=20_000, seed=3)
    s = numerics.summary(res)
    for name, asym in (("float64", 1e-12), ("float32", 1e-5)):
        assert s[name]["always_finite"] and s[name]["final_status"] == 0, name
        assert s[name]["failed_updates"] == 0
        assert s[name]["min_eig_min"] > 0
        assert s[name]["asymmetry_max"] < asym
        assert s[name]["cond_max"] < 1e8
    assert s["f32_minus_f64_over_sd_max"] < 0.05
    # the estimate is consistent with its covariance (3-dof NEES, loosely)
    assert 0.3 < s["nees_mean"] < 6.0
