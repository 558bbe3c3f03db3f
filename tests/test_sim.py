"""Tests for jaxslam.sim: scenario paths, sensor statistics, detections, realistic mode,
batching, and the true loop events.

Every check compares against an independent reference: a numpy re-integration of eq. (2), a
numpy range/bearing formula, a beam sweep written from its specification, chi-square /
normal / binomial / Poisson bounds on the noise, and hand-built paths for the loop truth.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import numpy as np
import pytest
from scipy import stats

from jaxslam import sim

SIDED = 0.999  # two-sided coverage of every statistical bound
Z = stats.norm.ppf(0.5 + SIDED / 2)  # 3.29

# One configuration for the nominal statistics: enough return slots that nothing is truncated.
NOMINAL = sim.SimConfig(m_max=12)
REALISTIC = sim.SimConfig(realistic=True)
# Dense field, one slot, every swept landmark detected, no clutter: overflow is deterministic.
DENSE = sim.SimConfig(m_max=1, landmark_spacing=2.0, p_detect=1.0, clutter_rate=0.0)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def as_np(tree):
    return jax.tree.map(np.asarray, tree)


def assert_gaussian(residual, sigma, what):
    """Mean ~ 0 (normal bound) and variance ~ sigma^2 (chi-square interval)."""
    r = np.asarray(residual, float).ravel()
    n = r.size
    assert n > 100, f"{what}: only {n} samples"
    mean = r.mean()
    assert abs(mean) <= Z * sigma / math.sqrt(n), f"{what}: mean {mean:.3g} (sigma {sigma:.3g})"
    chi = np.sum((r - mean) ** 2) / sigma**2
    lo, hi = stats.chi2.ppf([(1 - SIDED) / 2, (1 + SIDED) / 2], n - 1)
    assert lo <= chi <= hi, (
        f"{what}: std {math.sqrt(chi / (n - 1)) * sigma:.4g} vs sigma {sigma:.4g} (n={n})"
    )


def true_range_bearing(pose, landmark):
    """Eq. (3) in numpy: range and wrapped bearing from pose [x, y, phi] to landmark."""
    d = np.asarray(landmark) - np.asarray(pose)[..., :2]
    return np.hypot(d[..., 0], d[..., 1]), wrap(np.arctan2(d[..., 1], d[..., 0]) - pose[..., 2])


def beam(t, config):
    """Specified sweep: starts at +fov, sweeps at the scan rate to -fov and back."""
    fov = math.radians(config.sonar_fov_deg)
    half = 2 * fov / math.radians(config.sonar_scan_rate_deg)  # time of one sweep
    u = np.mod(t, 2 * half) / half  # 0..2
    return fov * np.where(u <= 1, 1 - 2 * u, 2 * u - 3)


def swept_sector(t_end, config):
    """(lo, hi) of the bearings the beam covers during (t_end - dt, t_end]."""
    fov = math.radians(config.sonar_fov_deg)
    half = 2 * fov / math.radians(config.sonar_scan_rate_deg)
    t0, t1 = t_end - config.dt, t_end
    b0, b1 = beam(t0, config), beam(t1, config)
    lo, hi = np.minimum(b0, b1), np.maximum(b0, b1)
    # a turn-around strictly inside the step reaches an end of the sector
    m = np.floor(t1 / half - 1e-9)
    inside = m * half > t0 + 1e-9
    end = np.where(m % 2 == 0, fov, -fov)
    lo = np.where(inside, np.minimum(lo, end), lo)
    hi = np.where(inside, np.maximum(hi, end), hi)
    hb = 0.5 * math.radians(config.sonar_beam_deg)
    return lo - hb, hi + hb


def integrate_eq2(pose0, control, dt):
    """Independent numpy integration of eq. (2) (noise free)."""
    pose = np.empty((len(control) + 1, 5))
    pose[0] = pose0
    x, y, phi, vx, vy = pose0
    for k, (ax, ay, w) in enumerate(control):
        sx = vx * dt + 0.5 * ax * dt**2
        sy = vy * dt + 0.5 * ay * dt**2
        x, y = x + sx * np.cos(phi) - sy * np.sin(phi), y + sx * np.sin(phi) + sy * np.cos(phi)
        phi, vx, vy = phi + w * dt, vx + ax * dt, vy + ay * dt
        pose[k + 1] = [x, y, phi, vx, vy]
    return pose


@functools.lru_cache
def scenario_revisits(name, every):
    """revisit_flags(8 m, 120 m) of a scenario's path sampled every `every` steps."""
    path = sim.scenario_path(name)
    return revisit_flags(path.pose[::every, :2], path.path_length[::every], 8.0, 120.0)


def revisit_flags(xy, s, radius, l_min):
    """Per point: some earlier point at least l_min of path back lies within radius."""
    flag = np.zeros(len(xy), bool)
    closest = np.inf
    for i in range(0, len(xy), 400):
        d = np.linalg.norm(xy[i : i + 400, None] - xy[None], axis=-1)
        d = np.where(s[i : i + 400, None] - s[None] >= l_min, d, np.inf)
        closest = min(closest, d.min())
        flag[i : i + 400] = (d <= radius).any(axis=1)
    return flag, closest


def count_runs(flag):
    f = np.concatenate([[False], flag])
    return int(np.sum(~f[:-1] & f[1:]))


# ---------------------------------------------------------------------------------------------
# Scenario paths


@pytest.mark.parametrize("name", sim.SCENARIOS)
def test_scenario_duration_speed_and_eq2(name):
    dt = 0.1
    path = sim.scenario_path(name, dt)
    assert 600.0 <= path.t[-1] <= 1800.0
    np.testing.assert_allclose(path.t, np.arange(len(path.t)) * dt)
    assert path.pose.shape == (len(path.t), 5) and path.control.shape == (len(path.t) - 1, 3)
    speed = np.hypot(path.pose[:, 3], path.pose[:, 4])
    assert abs(np.median(speed) - 1.5) < 0.05
    assert np.all(speed <= 1.5 + 1e-9) and np.all(speed >= 0.5 - 1e-9)
    ref = integrate_eq2(path.pose[0], path.control, dt)
    np.testing.assert_allclose(path.pose[:, [0, 1, 3, 4]], ref[:, [0, 1, 3, 4]], atol=1e-6)
    np.testing.assert_allclose(wrap(path.pose[:, 2] - ref[:, 2]), 0.0, atol=1e-9)
    assert np.all(np.abs(path.pose[:, 2]) <= np.pi)
    steps = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(path.path_length, np.concatenate([[0.0], np.cumsum(steps)]))


def test_unknown_scenario():
    with pytest.raises(ValueError, match="unknown scenario"):
        sim.scenario_path("nope")


@pytest.mark.parametrize(
    ("name", "min_revisits"),
    [("one_loop", 1), ("three_loops", 3), ("lawnmower", 3), ("figure_eight", 2)],
)
def test_scenario_structure_loops(name, min_revisits):
    flag, closest = scenario_revisits(name, 4)  # 0.6 m apart
    assert count_runs(flag) >= min_revisits
    assert closest < 8.0


def test_three_loops_revisits_start_three_times():
    path = sim.scenario_path("three_loops")
    near_start = np.linalg.norm(path.pose[:, :2] - path.pose[0, :2], axis=1) <= 8.0
    assert count_runs(near_start & (path.path_length >= 120.0)) >= 3


def test_figure_eight_retraces_itself():
    flag, _ = scenario_revisits("figure_eight", 4)
    assert flag.mean() > 0.4  # the second eight lies on the first


def test_no_loop_never_revisits():
    flag, closest = scenario_revisits("no_loop", 2)  # 0.3 m apart
    assert not flag.any()
    assert closest > 8.0 + 0.3


# ---------------------------------------------------------------------------------------------
# Simulated missions (module fixtures: one compile per configuration)


@pytest.fixture(scope="module")
def keys():
    return jax.random.split(jax.random.key(20240611), 3)


@pytest.fixture(scope="module")
def batch(keys):
    return as_np(sim.simulate_batch(keys, "no_loop", NOMINAL))


def unbatch(b, i):
    return jax.tree.map(lambda a: a[i], b)


def test_mission_truth_matches_path(batch):
    path = sim.scenario_path("no_loop")
    for i in range(3):
        m = unbatch(batch, i)
        np.testing.assert_allclose(m.t, path.t[1:])
        np.testing.assert_allclose(m.true_pose, path.pose[1:])
        np.testing.assert_allclose(m.initial_pose, path.pose[0])
        np.testing.assert_allclose(m.inputs.dt, NOMINAL.dt)
        assert m.landmarks.shape == (sim.n_landmarks("no_loop", NOMINAL), 2)
        assert sim.n_landmarks("no_loop", NOMINAL) == round(path.path_length[-1] / 20.0)
        # every landmark lies within the corridor of the path
        d = np.linalg.norm(m.landmarks[:, None] - path.pose[None, ::2, :2], axis=-1).min(axis=1)
        assert np.all(d <= NOMINAL.corridor + 0.5)


def test_imu_noise(batch):
    control = sim.scenario_path("no_loop").control
    err = batch.inputs.control - control[None]
    assert_gaussian(err[..., 0], NOMINAL.sigma_acc, "ax")
    assert_gaussian(err[..., 1], NOMINAL.sigma_acc, "ay")
    assert_gaussian(err[..., 2], NOMINAL.sigma_gyro, "w")


@pytest.mark.parametrize(("sensor", "rate"), [("compass", 5.0), ("dvl", 2.0)])
def test_nav_rates(batch, sensor, rate):
    count = getattr(batch.inputs, f"{sensor}_count")
    t = batch.t[0]
    expected = np.isclose(t * rate, np.round(t * rate), atol=1e-6)  # t a multiple of 1/rate
    assert expected.sum() == pytest.approx(t[-1] * rate, abs=1)
    for i in range(3):
        np.testing.assert_array_equal(count[i], expected.astype(int))


def test_compass_noise(batch):
    on = batch.inputs.compass_count > 0
    err = wrap(batch.inputs.compass - batch.true_pose[..., 2])[on]
    assert_gaussian(err, math.radians(NOMINAL.sigma_compass_deg), "compass")


def test_dvl_noise(batch):
    on = batch.inputs.dvl_count > 0
    err = (batch.inputs.dvl - batch.true_pose[..., 3:5])[on]
    assert_gaussian(err[:, 0], NOMINAL.sigma_dvl, "dvl vx")
    assert_gaussian(err[:, 1], NOMINAL.sigma_dvl, "dvl vy")


def landmark_returns(m):
    """(step, slot) of the valid landmark returns and their true range / bearing."""
    inp = m.inputs
    k, j = np.nonzero(inp.sonar_valid & (inp.sonar_id >= 0))
    r, b = true_range_bearing(m.true_pose[k, :3], m.landmarks[inp.sonar_id[k, j]])
    return k, j, r, b


def test_sonar_noise(batch):
    er, eb = [], []
    for i in range(3):
        m = unbatch(batch, i)
        k, j, r, b = landmark_returns(m)
        er.append(m.inputs.sonar[k, j, 0] - r)
        eb.append(wrap(m.inputs.sonar[k, j, 1] - b))
    assert_gaussian(np.concatenate(er), NOMINAL.sigma_range, "range")
    assert_gaussian(np.concatenate(eb), math.radians(NOMINAL.sigma_bearing_deg), "bearing")


def test_returns_inside_sonar_field(batch):
    cfg = NOMINAL
    edge = math.radians(cfg.sonar_fov_deg + 0.5 * cfg.sonar_beam_deg) + 1e-9
    for i in range(3):
        m = unbatch(batch, i)
        inp = m.inputs
        assert np.all(inp.sonar_id[~inp.sonar_valid] == -1)
        lo, hi = swept_sector(m.t, cfg)
        # landmarks: their true position is in range and in the beam swept during the step
        k, _, r, b = landmark_returns(m)
        assert k.size > 100
        assert np.all((r >= cfg.sonar_min_range) & (r <= cfg.sonar_max_range))
        assert np.all(np.abs(b) <= edge)
        assert np.all((b >= lo[k] - 1e-9) & (b <= hi[k] + 1e-9))
        # clutter: the reading itself is in range and in the swept beam
        k, j = np.nonzero(inp.sonar_valid & (inp.sonar_id < 0))
        assert k.size > 0
        z = inp.sonar[k, j]
        assert np.all((z[:, 0] >= cfg.sonar_min_range) & (z[:, 0] <= cfg.sonar_max_range))
        assert np.all((z[:, 1] >= lo[k] - 1e-9) & (z[:, 1] <= hi[k] + 1e-9))
        # no landmark twice in one step
        for row, ok in zip(inp.sonar_id, inp.sonar_valid, strict=True):
            ids = row[ok & (row >= 0)]
            assert len(set(ids.tolist())) == ids.size


def test_detection_probability(batch):
    cfg = NOMINAL
    n_swept = n_hit = 0
    for i in range(3):
        m = unbatch(batch, i)
        assert np.all(m.inputs.sonar_overflow == 0)  # nothing truncated with m_max=12
        r, b = true_range_bearing(m.true_pose[:, None, :3], m.landmarks[None])  # (T, L)
        lo, hi = swept_sector(m.t, cfg)
        swept = (
            (r >= cfg.sonar_min_range)
            & (r <= cfg.sonar_max_range)
            & (b >= lo[:, None])
            & (b <= hi[:, None])
        )
        hit = np.zeros_like(swept)
        k, j = np.nonzero(m.inputs.sonar_valid & (m.inputs.sonar_id >= 0))
        hit[k, m.inputs.sonar_id[k, j]] = True
        assert not np.any(hit & ~swept)
        n_swept += int(swept.sum())
        n_hit += int(hit.sum())
    lo_n, hi_n = stats.binom.ppf([(1 - SIDED) / 2, (1 + SIDED) / 2], n_swept, cfg.p_detect)
    assert n_swept > 1000
    assert lo_n <= n_hit <= hi_n, (n_hit, n_swept)


def test_clutter_rate(batch):
    n = int(np.sum(batch.inputs.sonar_valid & (batch.inputs.sonar_id < 0)))
    lam = NOMINAL.clutter_rate * float(np.sum(batch.inputs.dt))
    lo, hi = stats.poisson.ppf([(1 - SIDED) / 2, (1 + SIDED) / 2], lam)
    assert lo <= n <= hi, (n, lam)


def test_sonar_overflow_dense_field():
    cfg = DENSE
    m = as_np(sim.simulate_jit(jax.random.key(7), scenario="no_loop", config=cfg))
    inp = m.inputs
    assert inp.sonar.shape[1] == 1
    r, b = true_range_bearing(m.true_pose[:, None, :3], m.landmarks[None])
    lo, hi = swept_sector(m.t, cfg)
    in_range = (r >= cfg.sonar_min_range) & (r <= cfg.sonar_max_range)
    swept = in_range & (b >= lo[:, None]) & (b <= hi[:, None])
    # tolerate rare disagreements at the exact edge of the beam (floating point)
    margin = 1e-7
    sure = in_range & (b >= lo[:, None] + margin) & (b <= hi[:, None] - margin)
    maybe = in_range & (b >= lo[:, None] - margin) & (b <= hi[:, None] + margin)
    total = inp.sonar_valid.sum(axis=1) + inp.sonar_overflow
    assert np.all(total >= sure.sum(axis=1)) and np.all(total <= maybe.sum(axis=1))
    np.testing.assert_array_equal(total, swept.sum(axis=1))
    np.testing.assert_array_equal(inp.sonar_overflow, np.maximum(swept.sum(axis=1) - 1, 0))
    assert inp.sonar_overflow.sum() > 100
    assert np.all(inp.sonar_valid[inp.sonar_overflow > 0])


# ---------------------------------------------------------------------------------------------
# Realistic mode


@pytest.fixture(scope="module")
def realistic():
    return as_np(sim.simulate_jit(jax.random.key(3), scenario="no_loop", config=REALISTIC))


def test_realistic_dvl_scale(realistic):
    m, cfg = realistic, REALISTIC
    on = m.inputs.dvl_count > 0
    v, z = m.true_pose[on, 3], m.inputs.dvl[on, 0]
    scale = np.sum(v * z) / np.sum(v * v)  # least squares through the origin
    se = cfg.sigma_dvl / math.sqrt(np.sum(v * v))
    assert abs(scale - float(m.dvl_scale)) <= Z * se
    assert float(m.dvl_scale) != 1.0
    assert abs(float(m.dvl_scale) - 1.0) < 5 * cfg.dvl_scale_std
    assert_gaussian(z - float(m.dvl_scale) * v, cfg.sigma_dvl, "realistic dvl vx")
    assert_gaussian(
        m.inputs.dvl[on, 1] - float(m.dvl_scale) * m.true_pose[on, 4],
        cfg.sigma_dvl,
        "realistic dvl vy",
    )


def test_realistic_compass_bias(realistic):
    m, cfg = realistic, REALISTIC
    bias = m.compass_bias
    assert bias.shape == m.t.shape
    assert np.all(bias != 0.0)
    # slowly varying: per-step increments are a random walk of the configured density
    walk = math.radians(cfg.compass_bias_walk_deg) * math.sqrt(cfg.dt)
    assert_gaussian(np.diff(bias), walk, "bias increments")
    assert abs(bias[0]) < 5 * math.radians(cfg.compass_bias_deg)
    # the readings carry that bias: heading - truth - bias is the white compass noise
    on = m.inputs.compass_count > 0
    sigma = math.radians(cfg.sigma_compass_deg)
    err = wrap(m.inputs.compass - m.true_pose[:, 2])
    assert_gaussian(wrap(err - bias)[on], sigma, "compass minus bias")
    # the bias is visible in the data: the mean error over 60 s windows tracks it
    idx = np.flatnonzero(on)
    windows = np.array_split(idx, len(idx) // 300)
    for w in windows:
        assert abs(err[w].mean() - bias[w].mean()) <= Z * sigma / math.sqrt(len(w))
    # ... and it is not zero: the window means are inconsistent with an unbiased compass
    z2 = sum(len(w) * err[w].mean() ** 2 for w in windows) / sigma**2
    assert z2 > stats.chi2.ppf(SIDED, len(windows))


def test_realistic_gyro_bias(realistic):
    m, cfg = realistic, REALISTIC
    gyro = m.gyro_bias
    assert gyro.shape == m.t.shape
    assert np.all(gyro != 0.0)
    # a random walk of the configured density from an initial draw of the configured std
    step = math.radians(cfg.gyro_bias_walk_deg_s) * math.sqrt(cfg.dt)
    assert_gaussian(np.diff(gyro), step, "gyro bias increments")
    assert abs(gyro[0]) < 5 * math.radians(cfg.gyro_bias_deg_s)
    # the IMU's yaw rate carries it: reading - true control - bias is the white gyro noise
    control = sim.scenario_path("no_loop").control
    assert_gaussian(m.inputs.control[:, 2] - control[:, 2] - gyro, cfg.sigma_gyro, "w - bias")
    # ... and it is visible: the mean error over 60 s windows is inconsistent with none
    err = m.inputs.control[:, 2] - control[:, 2]
    windows = np.array_split(np.arange(len(err)), len(err) // 600)
    z2 = sum(len(w) * err[w].mean() ** 2 for w in windows) / cfg.sigma_gyro**2
    assert z2 > stats.chi2.ppf(SIDED, len(windows))


def test_the_gyro_bias_leaves_the_other_realistic_draws_as_they_were(realistic):
    # with no gyro bias the realistic mission is the one drawn before the gyro bias existed
    # (the same compass bias, DVL scale, noise and returns; the IMU without a bias)
    cfg = REALISTIC.replace(gyro_bias_deg_s=0.0, gyro_bias_walk_deg_s=0.0)
    flat = as_np(sim.simulate_jit(jax.random.key(3), scenario="no_loop", config=cfg))
    np.testing.assert_array_equal(flat.gyro_bias, 0.0)
    for name in ("compass_bias", "dvl_scale", "true_pose", "landmarks"):
        np.testing.assert_array_equal(getattr(flat, name), getattr(realistic, name))
    for name, a in flat.inputs._asdict().items():
        b = getattr(realistic.inputs, name)
        if name == "control":
            np.testing.assert_array_equal(a[:, :2], b[:, :2])
            np.testing.assert_allclose(b[:, 2] - a[:, 2], realistic.gyro_bias, atol=1e-15)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


FIXES = sim.SimConfig(fix_interval=5.0, fix_std=2.0)


def test_position_fixes_every_interval_with_their_noise():
    m = as_np(sim.simulate_jit(jax.random.key(4), scenario="no_loop", config=FIXES))
    inp = m.inputs
    expected = np.isclose(m.t / 5.0, np.round(m.t / 5.0), atol=1e-6)  # t a multiple of 5 s
    np.testing.assert_array_equal(inp.fix_count, expected.astype(int))
    on = inp.fix_count > 0
    assert on.sum() == int(m.t[-1] // 5.0)
    assert_gaussian((inp.fix - m.true_pose[:, :2])[on], FIXES.fix_std, "fix error")
    np.testing.assert_array_equal(inp.fix_std, FIXES.fix_std)
    np.testing.assert_array_equal(inp.fix[~on], 0.0)
    # the fixes draw nothing the other sensors use: the rest is the mission without fixes
    plain = as_np(sim.simulate_jit(jax.random.key(4), scenario="no_loop", config=sim.SimConfig()))
    for name, a in plain.inputs._asdict().items():
        if not name.startswith("fix"):
            np.testing.assert_array_equal(a, getattr(inp, name), err_msg=name)
    np.testing.assert_array_equal(plain.inputs.fix_count, 0)


def test_position_fixes_stop_at_fix_until():
    cfg = FIXES.replace(fix_until=100.0)
    m = as_np(sim.simulate_jit(jax.random.key(4), scenario="no_loop", config=cfg))
    t_fix = m.t[m.inputs.fix_count > 0]
    np.testing.assert_allclose(t_fix, 5.0 * np.arange(1, 21), atol=1e-9)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"gyro_bias_deg_s": -0.1}, "'gyro_bias_deg_s' must be non-negative"),
        ({"gyro_bias_walk_deg_s": float("nan")}, "'gyro_bias_walk_deg_s' must be non-negative"),
        ({"fix_interval": -1.0}, "'fix_interval' must be non-negative"),
        ({"fix_interval": 0.05}, "'fix_interval' must be 0 \\(no fixes\\) or at least 'dt'"),
        ({"fix_interval": float("inf")}, "'fix_interval' must be 0"),
        ({"fix_std": 0.0}, "'fix_std' must be positive"),
        ({"fix_until": -1.0}, "'fix_until' must be non-negative"),
    ],
)
def test_bias_and_fix_settings_are_checked(change, message):
    with pytest.raises(ValueError, match=message):
        sim.SimConfig(**change)


def test_nominal_has_no_bias_or_scale(batch):
    assert np.all(batch.compass_bias == 0.0)
    assert np.all(batch.gyro_bias == 0.0)
    assert np.all(batch.inputs.fix_count == 0)
    np.testing.assert_array_equal(batch.dvl_scale, 1.0)
    on = batch.inputs.dvl_count > 0
    v, z = batch.true_pose[..., 3][on], batch.inputs.dvl[..., 0][on]
    scale = np.sum(v * z) / np.sum(v * v)
    assert abs(scale - 1.0) <= Z * NOMINAL.sigma_dvl / math.sqrt(np.sum(v * v))


# ---------------------------------------------------------------------------------------------
# Batching over keys


def test_batch_equals_single_runs(batch, keys):
    for i in range(3):
        one = as_np(sim.simulate_jit(keys[i], scenario="no_loop", config=NOMINAL))
        got = unbatch(batch, i)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(one), strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
            else:
                np.testing.assert_array_equal(a, b)


def test_keys_give_different_fields(batch):
    lm = batch.landmarks
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.all(np.abs(lm[i] - lm[j]).max(axis=1) > 0)
            assert not np.array_equal(batch.inputs.sonar_valid[i], batch.inputs.sonar_valid[j])


# ---------------------------------------------------------------------------------------------
# Loop-event truth on hand-built paths


def observe(t, xy, s, landmarks, max_range=40.0):
    """Every landmark within max_range is returned at every step (flat per-return arrays)."""
    d = np.linalg.norm(xy[:, None] - landmarks[None], axis=-1)
    k, lm = np.nonzero(d <= max_range)
    return t[k], xy[k], s[k], lm


def circle(radius, laps, speed=1.5, dt=0.1):
    """Counter-clockwise circle through the origin, heading +x, centred at (0, radius)."""
    t = np.arange(int(round(laps * 2 * np.pi * radius / (speed * dt))) + 1) * dt
    theta = speed * t / radius
    xy = np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], axis=1)
    return t, xy, speed * t


def test_straight_line_has_no_loops():
    t = np.arange(4001) * 0.1
    xy = np.stack([1.5 * t, np.zeros_like(t)], axis=1)
    rng = np.random.default_rng(0)
    field = np.stack([rng.uniform(0, 600, 40), rng.uniform(-30, 30, 40)], axis=1)
    obs = observe(t, xy, 1.5 * t, field)
    assert obs[0].size > 1000
    truth = sim.loop_events(*obs)
    assert truth.events.shape == (0, 2)
    assert truth.is_loop_return.shape == obs[0].shape and not truth.is_loop_return.any()


def test_circle_one_loop_event():
    r_gt, l_min, radius, speed, dt = 8.0, 120.0, 30.0, 1.5, 0.1
    t, xy, s = circle(radius, 1.2, speed, dt)
    landmark = np.array([[0.0, -10.0]])  # near the start, 10 m outside the circle
    obs = observe(t, xy, s, landmark)
    assert obs[0][0] == 0.0  # observed at the start
    truth = sim.loop_events(*obs, r_gt=r_gt, l_min=l_min, gap=20.0)
    assert truth.events.shape == (1, 2)
    # back within r_gt of the first observation point: chord 2 R sin(theta / 2) = r_gt
    theta = 2 * np.pi - 2 * math.asin(r_gt / (2 * radius))
    t_back = theta * radius / speed
    assert radius * theta >= l_min
    assert t_back - 1e-9 <= truth.events[0, 0] <= t_back + dt + 1e-9
    # the event lasts while the landmark is seen on the second lap
    assert truth.events[0, 1] == pytest.approx(obs[0].max())
    assert obs[0].max() > 2 * np.pi * radius / speed
    np.testing.assert_array_equal(truth.is_loop_return, obs[0] >= truth.events[0, 0])


def test_clutter_never_makes_a_loop():
    t, xy, s = circle(30.0, 1.2)
    rt, rxy, rs, lm = observe(t, xy, s, np.array([[0.0, -10.0], [0.0, 30.0]]))
    clutter = sim.loop_events(rt, rxy, rs, np.full_like(lm, -1))
    assert clutter.events.shape == (0, 2) and not clutter.is_loop_return.any()
    # mixed: clutter at every step changes neither the events nor is a loop return itself
    mt = np.concatenate([rt, t])
    mixed = sim.loop_events(
        mt,
        np.concatenate([rxy, xy]),
        np.concatenate([rs, s]),
        np.concatenate([lm, -np.ones(len(t), int)]),
    )
    alone = sim.loop_events(rt, rxy, rs, lm)
    np.testing.assert_allclose(mixed.events, alone.events)
    assert not mixed.is_loop_return[len(rt) :].any()


def test_l_min_condition():
    # circumference 94 m: coming back after one lap is a revisit but shorter than l_min = 120
    t, xy, s = circle(15.0, 1.5)
    obs = observe(t, xy, s, np.array([[0.0, 15.0]]))  # the centre: always in view
    assert sim.loop_events(*obs, l_min=120.0).events.shape == (0, 2)
    truth = sim.loop_events(*obs, l_min=80.0)
    assert truth.events.shape == (1, 2)
    assert truth.events[0, 0] >= 80.0 / 1.5


def test_r_gt_condition():
    # out along y = 0, back along y = 10: parallel tracks 10 m apart
    t = np.arange(3001) * 0.1
    x = np.where(t <= 150, 1.5 * t, 450 - 1.5 * t)
    xy = np.stack([x, np.where(t <= 150, 0.0, 10.0)], axis=1)
    obs = observe(t, xy, 1.5 * t, np.array([[100.0, 5.0], [50.0, -5.0]]))
    assert sim.loop_events(*obs, r_gt=8.0).events.shape == (0, 2)
    assert sim.loop_events(*obs, r_gt=12.0).events.shape[0] >= 1


def two_runs(separation, gap):
    """Landmark 0 seen at t = 0, then re-seen from the same spot 200 m later in two runs."""
    run1 = 100.0 + np.arange(6.0)
    run2 = run1[-1] + separation + np.arange(6.0)
    t = np.concatenate([[0.0], run1, run2])
    s = np.concatenate([[0.0], np.full(12, 200.0)])
    return sim.loop_events(t, np.zeros((13, 2)), s, np.zeros(13, int), gap=gap)


@pytest.mark.parametrize(("separation", "n_events"), [(15.0, 1), (19.9, 1), (20.0, 2), (25.0, 2)])
def test_gap_merges_runs(separation, n_events):
    truth = two_runs(separation, gap=20.0)
    assert truth.events.shape == (n_events, 2)
    np.testing.assert_array_equal(truth.is_loop_return, [False] + [True] * 12)
    assert truth.events[0, 0] == 100.0 and truth.events[-1, 1] == 105.0 + separation + 5
    if n_events == 2:
        np.testing.assert_allclose(
            truth.events, [[100.0, 105.0], [105.0 + separation, 110.0 + separation]]
        )


# ---------------------------------------------------------------------------------------------
# Loop truth of simulated missions


def test_mission_loop_truth_one_loop():
    cfg = NOMINAL
    m = sim.simulate_jit(jax.random.key(11), scenario="one_loop", config=cfg)
    truth = sim.mission_loop_truth(m, cfg)
    assert truth.is_loop_return.shape == (int(np.sum(np.asarray(m.inputs.sonar_valid))),)
    assert truth.events.shape[0] >= 1 and truth.is_loop_return.any()
    assert np.all(truth.events[:, 1] >= truth.events[:, 0])
    # no event before the vehicle has driven l_min (it starts at 0.5 m/s, cruises at 1.5 m/s)
    assert truth.events[0, 0] >= cfg.l_min / cfg.speed


def test_mission_loop_truth_no_loop(batch):
    for i in range(3):
        m = unbatch(batch, i)
        truth = sim.mission_loop_truth(m, NOMINAL)
        assert truth.is_loop_return.shape == (int(m.inputs.sonar_valid.sum()),)
        assert truth.events.shape == (0, 2) and not truth.is_loop_return.any()


# ---------------------------------------------------------------------------------------------
# The compiled simulator: noise levels traced, the rest static


def test_noise_levels_are_traced_so_a_noise_sweep_compiles_once():
    """Configs that differ only in noise levels share one compiled simulator and give the
    missions of the simulator compiled with the whole config static (to rounding in float64,
    the same draws); a field that shapes the mission compiles another."""
    base = sim.SimConfig(realistic=True, fix_interval=5.0, max_duration=40.0, m_max=3)
    plain = jax.jit(sim.simulate, static_argnames=("scenario", "config"))
    key = jax.random.key(3)
    before = sim._simulate_one._cache_size()
    for scale in (0.5, 2.0):
        levels = {name: getattr(base, name) * scale for name in sim.NOISE_FIELDS}
        levels["p_detect"] = 0.9 * scale / 2
        config = dataclasses.replace(base, **levels)
        got = as_np(sim.simulate_jit(key, "one_loop", config))
        want = as_np(plain(key, "one_loop", config))
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            assert a.dtype == b.dtype
            if np.issubdtype(a.dtype, np.floating):  # XLA orders a product with a constant
                np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-16)  # differently: 1 ulp
            else:
                np.testing.assert_array_equal(a, b)
    assert sim._simulate_one._cache_size() == before + 1

    # the noise reaches the readings: the fixes' errors follow fix_std
    def fix_error_std(config):
        m = as_np(sim.simulate_jit(key, "one_loop", config))
        has = m.inputs.fix_count > 0
        return np.std(m.inputs.fix[has] - m.true_pose[has, :2])

    assert fix_error_std(dataclasses.replace(base, fix_std=4.0)) > 3 * fix_error_std(base)
    assert sim._simulate_one._cache_size() == before + 1
    sim.simulate_jit(key, "one_loop", dataclasses.replace(base, m_max=4))
    assert sim._simulate_one._cache_size() == before + 2


def test_steps_in_whole_blocks_and_one_program_for_any_batch(monkeypatch):
    """The steps run in whole blocks of ``_STEP_BLOCK`` (the last one padded and cut off): the
    readings equal those of one block holding every step, no padding (to an ulp: another
    vector width); ``simulate_batch`` compiles one program for any batch size, and its
    missions are those of ``simulate_jit``, key by key."""
    config = sim.SimConfig(realistic=True, max_duration=60.0, m_max=3, fix_interval=5.0)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(5), i))(np.arange(3))
    before = sim._simulate_one._cache_size()
    three = as_np(sim.simulate_batch(keys, "one_loop", config))
    two = as_np(sim.simulate_batch(keys[:2], "one_loop", config))
    one = as_np(sim.simulate_jit(keys[2], "one_loop", config))
    assert sim._simulate_one._cache_size() == before + 1
    steps = three.t.shape[1]
    assert steps == 600 and steps % sim._STEP_BLOCK  # one whole block and one padded
    leaves = (jax.tree.leaves(three), jax.tree.leaves(two), jax.tree.leaves(one))
    for a, b, c in zip(*leaves, strict=True):
        np.testing.assert_array_equal(a[:2], b)
        np.testing.assert_array_equal(a[2], c)

    monkeypatch.setattr(sim, "_STEP_BLOCK", 4096)  # every step in one block, none padded
    whole = as_np(jax.jit(lambda k: sim.simulate(k, "one_loop", config))(keys[2]))
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(whole), strict=True):
        assert a.shape == b.shape
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-13)
        else:
            np.testing.assert_array_equal(a, b)
