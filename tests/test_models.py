"""Tests for jaxslam.models against finite differences and the independent numpy reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import models
from tests import reference_ekf as ref

PI = np.pi
FD_STEP = 1e-6


def central_difference(f, x, h=FD_STEP, angle_rows=()):
    """Batched Jacobians of f: (B, n) -> (B, m) at the rows of x by central differences.

    Output rows listed in ``angle_rows`` are angles: their differences are wrapped, so a step
    straddling the +-pi cut does not produce a 2 pi jump. Plain numpy float64.
    """
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for i in range(x.shape[-1]):
        e = np.zeros_like(x)
        e[..., i] = h
        d = np.asarray(f(x + e)) - np.asarray(f(x - e))
        for r in angle_rows:
            d[..., r] = ref.wrap_angle(d[..., r])
        cols.append(d / (2 * h))
    return np.stack(cols, axis=-1)


motion_b = jax.jit(jax.vmap(models.motion))
motion_jacobian_b = jax.jit(jax.vmap(models.motion_jacobian))
sonar_b = jax.jit(jax.vmap(models.sonar))
sonar_jacobians_b = jax.jit(jax.vmap(models.sonar_jacobians))
inverse_sonar_b = jax.jit(jax.vmap(models.inverse_sonar))
inverse_sonar_jacobians_b = jax.jit(jax.vmap(models.inverse_sonar_jacobians))


def random_poses(seed, count):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [
            rng.uniform(-20, 20, count),
            rng.uniform(-20, 20, count),
            rng.uniform(-PI, PI, count),
            rng.uniform(-2, 2, count),
            rng.uniform(-2, 2, count),
        ]
    )


def random_landmarks_around(pose3, seed, count):
    """Landmarks at ranges in [1, 30] m and arbitrary directions from ``pose3``."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(1, 30, count)
    a = rng.uniform(-PI, PI, count)
    return np.column_stack([pose3[0] + r * np.cos(a), pose3[1] + r * np.sin(a)])


# ------------------------------------------------------------------------------------------
# wrap_angle
# ------------------------------------------------------------------------------------------

EDGE_ANGLES = [
    0.0,
    -0.0,
    PI,
    -PI,
    np.nextafter(PI, 0.0),
    np.nextafter(PI, 4.0),
    np.nextafter(-PI, 0.0),
    2 * PI,
    -2 * PI,
    3 * PI,
    -3 * PI,
    4 * PI,
    -5 * PI,
    101 * PI,
    -101 * PI,
    1e6 * PI,
    -1e6 * PI,
    1e15,
    -1e15,
    1e-300,
    -1e-300,
    7.0,
    -7.0,
]


def assert_in_range(w):
    w = np.asarray(w)
    assert np.all(np.isfinite(w))
    assert np.all(w >= -PI), w[w < -PI]
    assert np.all(w < PI), w[w >= PI]


def assert_same_angle(a, b, atol):
    """a and b differ by a multiple of 2 pi (up to atol, measured on the circle)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    assert np.allclose(np.sin(d), 0.0, atol=atol) and np.all(np.cos(d) > 0), d


def test_wrap_angle_edge_values():
    a = np.array(EDGE_ANGLES)
    w = np.asarray(models.wrap_angle(jnp.asarray(a)))
    assert_in_range(w)
    assert w[2] == -PI and w[3] == -PI  # both ends of the circle map to -pi
    assert w[0] == 0.0 and w[7] == 0.0 and w[8] == 0.0
    assert w[9] == -PI and w[10] == -PI
    # same direction as the input; the tolerance grows with |a| because a itself is rounded
    for ai, wi in zip(a, w, strict=True):
        assert_same_angle(ai, wi, atol=1e-15 * max(1.0, abs(ai)))


def test_wrap_angle_many_values():
    rng = np.random.default_rng(1)
    a = np.concatenate(
        [
            rng.uniform(-50, 50, 20000),
            rng.uniform(-1e6, 1e6, 20000),
            # integer multiples of pi and their float neighbours
            np.arange(-200, 201) * PI,
            np.nextafter(np.arange(-200, 201) * PI, np.inf),
            np.nextafter(np.arange(-200, 201) * PI, -np.inf),
        ]
    )
    w = np.asarray(models.wrap_angle(jnp.asarray(a)))
    assert_in_range(w)
    assert_same_angle(a, w, atol=1e-9)
    # idempotent on its range
    np.testing.assert_array_equal(np.asarray(models.wrap_angle(jnp.asarray(w))), w)


def test_wrap_angle_float32():
    a = np.array([0.0, np.float32(PI), -np.float32(PI), 3 * np.float32(PI), 1000.0], np.float32)
    w = np.asarray(models.wrap_angle(jnp.asarray(a)))
    assert w.dtype == np.float32
    assert np.all(w >= -np.float32(PI)) and np.all(w < np.float32(PI))
    assert_same_angle(a, w, atol=1e-4)


def test_wrap_angle_just_below_minus_pi():
    a = np.nextafter(-PI, -np.inf)  # -3.1415926535897936
    w = float(models.wrap_angle(jnp.asarray(a)))
    assert -PI <= w < PI, w
    # the same rounding surfaces through the sonar bearing
    pose = jnp.array([0.0, 0.0, 4.440892098500626e-16])  # one ulp of pi
    b = float(models.sonar(pose, jnp.array([-1.0, -1e-300]))[1])
    assert -PI <= b < PI, b


def test_sonar_bearing_is_wrapped():
    # landmarks behind / beside a vehicle with large headings: arctan2 - phi leaves [-pi, pi)
    rng = np.random.default_rng(2)
    poses3 = np.column_stack(
        [rng.uniform(-5, 5, 500), rng.uniform(-5, 5, 500), rng.uniform(-PI, PI, 500)]
    )
    a = rng.uniform(-PI, PI, 500)
    lms = poses3[:, :2] + rng.uniform(0.5, 10, 500)[:, None] * np.column_stack(
        [np.cos(a), np.sin(a)]
    )
    z = np.asarray(sonar_b(poses3, lms))
    assert np.all((z[:, 1] >= -PI) & (z[:, 1] < PI))
    raw = np.arctan2(lms[:, 1] - poses3[:, 1], lms[:, 0] - poses3[:, 0]) - poses3[:, 2]
    assert np.any(np.abs(raw) > PI)  # the wrap is exercised
    h = np.array([ref.range_bearing(p, m)[0] for p, m in zip(poses3, lms, strict=True)])
    np.testing.assert_allclose(z[:, 0], h[:, 0], rtol=1e-13)
    assert_same_angle(z[:, 1], h[:, 1], atol=1e-12)
    # heading -pi + 0.1, landmark along -x: raw bearing 2 pi - 0.1 wraps to -0.1
    z = np.asarray(models.sonar(jnp.array([0.0, 0.0, -PI + 0.1]), jnp.array([-3.0, 1e-12])))
    np.testing.assert_allclose(z, [3.0, -0.1], atol=1e-11)
    # heading pi - 0.1, landmark along -y: raw bearing -3 pi / 2 + 0.1 wraps to pi / 2 + 0.1
    z = np.asarray(models.sonar(jnp.array([1.0, 1.0, PI - 0.1]), jnp.array([1.0, -1.0])))
    np.testing.assert_allclose(z, [2.0, PI / 2 + 0.1], atol=1e-12)


# ------------------------------------------------------------------------------------------
# Motion model
# ------------------------------------------------------------------------------------------


def random_controls(seed, count):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, (count, 3)), rng.uniform(0.01, 2.0, count)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_motion_matches_reference(seed):
    poses = random_poses(seed, 200)
    u, dt = random_controls(10 + seed, 200)
    got = np.asarray(motion_b(poses, u, dt))
    want = np.array([ref.predict_pose(p, d, *c)[0] for p, c, d in zip(poses, u, dt, strict=True)])
    np.testing.assert_allclose(got[:, [0, 1, 3, 4]], want[:, [0, 1, 3, 4]], rtol=1e-13, atol=1e-13)
    assert_same_angle(got[:, 2], want[:, 2], atol=1e-13)  # the reference wraps, motion does not


def test_motion_zero_dt_is_identity():
    pose = jnp.array([1.0, -2.0, 0.7, 0.3, -0.1])
    np.testing.assert_array_equal(models.motion(pose, jnp.array([1.0, 2.0, 3.0]), 0.0), pose)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_motion_jacobian_vs_finite_differences_and_reference(seed):
    poses = random_poses(100 + seed, 200)
    u, dt = random_controls(20 + seed, 200)
    jac = np.asarray(motion_jacobian_b(poses, u, dt))
    assert jac.shape == (200, 5, 5)
    fd = central_difference(lambda p: motion_b(p, u, dt), poses)
    np.testing.assert_allclose(jac, fd, rtol=1e-7, atol=1e-8)
    f_ref = np.array([ref.predict_pose(p, d, *c)[1] for p, c, d in zip(poses, u, dt, strict=True)])
    np.testing.assert_allclose(jac, f_ref, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sonar_jacobians_vs_finite_differences_and_reference(seed):
    poses3 = random_poses(200 + seed, 300)[:, :3]
    lms = np.concatenate(
        [random_landmarks_around(p, 300 + 17 * seed + k, 1) for k, p in enumerate(poses3)]
    )
    h_pose, h_lm = (np.asarray(a) for a in sonar_jacobians_b(poses3, lms))
    assert h_pose.shape == (300, 2, 3) and h_lm.shape == (300, 2, 2)
    fd_pose = central_difference(lambda p: sonar_b(p, lms), poses3, angle_rows=(1,))
    fd_lm = central_difference(lambda m: sonar_b(poses3, m), lms, angle_rows=(1,))
    np.testing.assert_allclose(h_pose, fd_pose, atol=1e-7)
    np.testing.assert_allclose(h_lm, fd_lm, atol=1e-7)

    z = np.asarray(sonar_b(poses3, lms))
    refs = [ref.range_bearing(p, m) for p, m in zip(poses3, lms, strict=True)]
    np.testing.assert_allclose(h_pose, np.array([r[1] for r in refs]), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(h_lm, np.array([r[2] for r in refs]), rtol=1e-12, atol=1e-14)
    h = np.array([r[0] for r in refs])
    np.testing.assert_allclose(z[:, 0], h[:, 0], rtol=1e-13)
    assert_same_angle(z[:, 1], h[:, 1], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_inverse_sonar_jacobians_vs_finite_differences_and_reference(seed):
    rng = np.random.default_rng(400 + seed)
    poses3 = random_poses(500 + seed, 200)[:, :3]
    z = np.column_stack([rng.uniform(0.5, 40, 200), rng.uniform(-PI, PI, 200)])
    g_x, g_z = (np.asarray(a) for a in inverse_sonar_jacobians_b(poses3, z))
    assert g_x.shape == (200, 2, 3) and g_z.shape == (200, 2, 2)
    fd_x = central_difference(lambda p: inverse_sonar_b(p, z), poses3)
    fd_z = central_difference(lambda zz: inverse_sonar_b(poses3, zz), z)
    np.testing.assert_allclose(g_x, fd_x, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(g_z, fd_z, rtol=1e-7, atol=1e-7)
    refs = [ref.init_landmark(p, zz[0], zz[1]) for p, zz in zip(poses3, z, strict=True)]
    lm = np.asarray(inverse_sonar_b(poses3, z))
    np.testing.assert_allclose(lm, np.array([r[0] for r in refs]), rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(g_x, np.array([r[1] for r in refs]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g_z, np.array([r[2] for r in refs]), rtol=1e-12, atol=1e-12)


def test_sonar_inverse_sonar_round_trip():
    rng = np.random.default_rng(7)
    poses = random_poses(8, 300)[:, :3]
    z = np.column_stack([rng.uniform(0.1, 50, 300), rng.uniform(-PI, PI, 300)])
    back = np.asarray(sonar_b(poses, inverse_sonar_b(poses, z)))
    np.testing.assert_allclose(back[:, 0], z[:, 0], rtol=1e-12)
    assert_same_angle(back[:, 1], z[:, 1], atol=1e-11)
    assert np.all((back[:, 1] >= -PI) & (back[:, 1] < PI))
    # and the other way round: a landmark seen and re-projected lands where it was
    lms = rng.uniform(-30, 30, (300, 2))
    again = np.asarray(inverse_sonar_b(poses, sonar_b(poses, lms)))
    np.testing.assert_allclose(again, lms, atol=1e-11)


def test_safe_norm_and_arctan2_gradients_at_vehicle_position():
    pose = jnp.array([1.5, -2.0, 0.4])
    lm = pose[:2]  # the landmark sits exactly at the vehicle
    z = models.sonar(pose, lm)
    np.testing.assert_allclose(np.asarray(z), [0.0, -0.4], atol=1e-15)
    h_pose, h_lm = jax.jit(models.sonar_jacobians)(pose, lm)
    assert np.all(np.isfinite(np.asarray(h_pose))) and np.all(np.isfinite(np.asarray(h_lm)))
    g_pose, g_lm = jax.jit(jax.grad(lambda p, m: jnp.sum(models.sonar(p, m)), argnums=(0, 1)))(
        pose, lm
    )
    assert np.all(np.isfinite(np.asarray(g_pose))) and np.all(np.isfinite(np.asarray(g_lm)))
    # the bearing still depends on phi with slope -1 (only the guarded terms are zeroed)
    np.testing.assert_allclose(np.asarray(h_pose)[1, 2], -1.0)
    # reverse mode through the primitives directly
    d = jnp.zeros(2)
    assert np.all(np.isfinite(np.asarray(jax.grad(models.safe_norm)(d))))
    ga = jax.grad(models.safe_arctan2, argnums=(0, 1))(0.0, 0.0)
    assert all(np.isfinite(float(g)) for g in ga)
    # away from the origin they are the plain functions and have the plain gradients
    v = jnp.array([3.0, -4.0])
    assert float(models.safe_norm(v)) == 5.0
    np.testing.assert_allclose(np.asarray(jax.grad(models.safe_norm)(v)), [0.6, -0.8])
    np.testing.assert_allclose(float(models.safe_arctan2(-4.0, 3.0)), np.arctan2(-4.0, 3.0))


def test_process_noise_cov_linear_in_dt():
    q_xy = jnp.array([0.1, 0.2])
    q_phi = jnp.asarray(0.03)
    q_v = jnp.array([0.05, 0.07])
    density = np.diag(np.array([0.1, 0.2, 0.03, 0.05, 0.07]) ** 2)
    for dt in [0.0, 0.01, 0.2, 1.0, 7.5]:
        q = np.asarray(models.process_noise_cov(q_xy, q_phi, q_v, jnp.asarray(dt)))
        np.testing.assert_allclose(q, density * dt, rtol=1e-14, atol=0)
    q1 = np.asarray(models.process_noise_cov(q_xy, q_phi, q_v, jnp.asarray(0.3)))
    q2 = np.asarray(models.process_noise_cov(q_xy, q_phi, q_v, jnp.asarray(0.6)))
    np.testing.assert_allclose(q2, 2 * q1, rtol=1e-14)
    assert np.count_nonzero(q1 - np.diag(np.diag(q1))) == 0


def test_process_noise_cov_heading_noise_grows_with_the_angle_turned():
    q_xy, q_phi, q_v = jnp.array([0.1, 0.2]), jnp.asarray(0.03), jnp.array([0.05, 0.07])
    plain = np.asarray(models.process_noise_cov(q_xy, q_phi, q_v, jnp.asarray(0.2)))
    walk = jnp.array([1e-3, 0.0])
    for w in [-0.7, 0.0, 0.25]:
        for q_turn in [0.0, 0.15, 2.0]:
            q = np.asarray(
                models.process_noise_cov(
                    q_xy, q_phi, q_v, jnp.asarray(0.2), walk, jnp.asarray(q_turn), jnp.asarray(w)
                )
            )
            # independent: the heading's variance rate is q_phi^2 + q_turn^2 |w|, per second
            rate = np.array([0.1**2, 0.2**2, 0.03**2 + q_turn**2 * abs(w), 0.05**2, 0.07**2])
            expect = np.diag(np.concatenate([rate, [1e-6, 0.0]]) * 0.2)
            np.testing.assert_allclose(q, expect, rtol=1e-14, atol=0)
    # off (0) is the plain Q bit for bit, even with a non-finite rate
    for w in [0.3, np.nan, np.inf]:
        off = models.process_noise_cov(
            q_xy, q_phi, q_v, jnp.asarray(0.2), None, jnp.asarray(0.0), jnp.asarray(w)
        )
        assert np.array_equal(np.asarray(off), plain)

    # finite gradients in q_turn at 0 and above, matching central differences
    def heading_var(qt):
        cov = models.process_noise_cov(q_xy, q_phi, q_v, jnp.asarray(0.2), None, qt, 0.4)
        return cov[2, 2]

    for qt in [0.0, 0.15]:
        g = float(jax.grad(heading_var)(jnp.asarray(qt)))
        fd = (
            float(heading_var(jnp.asarray(qt + 1e-6))) - float(heading_var(jnp.asarray(qt)))
        ) / 1e-6
        assert np.isfinite(g) and abs(g - fd) <= 1e-6 + 1e-5 * abs(fd)


def test_nav_residual_wraps_heading_only():
    z = jnp.array([PI - 0.05, 1.0, 2.0])
    pred = jnp.array([-PI + 0.05, 0.5, 2.5])
    r = np.asarray(models.nav_residual(z, pred))
    np.testing.assert_allclose(r, [-0.1, 0.5, -0.5], atol=1e-12)
