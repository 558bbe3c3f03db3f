"""The smoothed track (jaxslam.smoother, ``jaxslam run --smooth``): the RTS pass against the
independent numpy Kalman/RTS reference (tests/reference_smoother.py) on linear-Gaussian
problems, and on simulated missions a smoothed ATE below the causal one."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import cli, ekf, smoother
from jaxslam.contracts import FilterOptions, NavModel, StepInputs
from tests import reference_smoother as ref


def test_rts_pass_equals_the_reference_on_a_random_linear_system():
    rng = np.random.default_rng(0)
    problem = ref.random_linear_system(rng, n=5, T=40, m=3, missing=0.2)
    want = ref.kalman_rts(**problem)
    forward = smoother.ForwardPass(
        mean=jnp.asarray(want["filtered_means"]),
        cov=jnp.asarray(want["filtered_covs"]),
        predicted_mean=jnp.asarray(want["predicted_means"]),
        predicted_cov=jnp.asarray(want["predicted_covs"]),
        jacobian=jnp.asarray(np.stack(problem["F_list"])),
    )
    got = smoother.rts(forward, heading=None)
    np.testing.assert_allclose(got.mean, want["smoothed_means"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.cov, want["smoothed_covs"], rtol=0, atol=1e-9)


def _linear_nav_problem(steps=120, dt=0.1, phi=0.3, seed=1, compass_bias=False):
    """The paper's motion model made linear: the heading known and fixed (zero initial std, no
    heading noise, no yaw rate), no accelerations; DVL every step, a position fix every 10th.
    The state [x, y, vx, vy] then moves by F = [[I, dt R(phi)], [0, I]]. With
    ``compass_bias``: a compass every step reading phi + b, b a random walk (the state [x, y,
    vx, vy, b]); else no compass."""
    rng = np.random.default_rng(seed)
    q_xy, q_v, r_vel, fix_std = 0.05, 0.02, 0.03, 0.5
    walk, b_std, r_heading = 0.01, 0.05, 0.02
    n = 5 if compass_bias else 4
    c, s = np.cos(phi), np.sin(phi)
    f = np.eye(n)
    f[0:2, 2:4] = dt * np.array([[c, -s], [s, c]])
    q = np.diag([q_xy**2 * dt] * 2 + [q_v**2 * dt] * 2 + [walk**2 * dt] * (n - 4))
    x = np.array([0.0, 0.0, 1.0, 0.2, 0.0][:n])
    std0 = np.array([0.3, 0.3, 0.0, 0.1, 0.1])
    p0 = np.diag(np.concatenate([std0[[0, 1, 3, 4]], [b_std] * (n - 4)]) ** 2)
    x_true = x + rng.multivariate_normal(np.zeros(n), p0)
    dvl, fixes, has_fix, compass = [], [], [], []
    for k in range(steps):
        x_true = f @ x_true + rng.multivariate_normal(np.zeros(n), q)
        dvl.append(x_true[2:4] + rng.normal(size=2) * r_vel)
        has_fix.append(k % 10 == 9)
        fixes.append(x_true[:2] + rng.normal(size=2) * fix_std)
        compass.append(phi + (x_true[4] if compass_bias else 0.0) + rng.normal() * r_heading)
    inputs = StepInputs(
        dt=jnp.full(steps, dt),
        control=jnp.zeros((steps, 3)),
        compass=jnp.asarray(np.array(compass)),
        compass_count=jnp.full(steps, 1 if compass_bias else 0, jnp.int32),
        dvl=jnp.asarray(np.array(dvl)),
        dvl_count=jnp.ones(steps, jnp.int32),
        sonar=jnp.ones((steps, 0, 2)),
        sonar_valid=jnp.zeros((steps, 0), bool),
        sonar_id=jnp.zeros((steps, 0), jnp.int32),
        sonar_overflow=jnp.zeros(steps, jnp.int32),
        fix=jnp.asarray(np.array(fixes)),
        fix_std=jnp.full(steps, fix_std),
        fix_count=jnp.asarray(np.array(has_fix), jnp.int32),
    )
    noise = ekf.default_noise(jnp.float64)._replace(
        q_xy=jnp.full(2, q_xy),
        q_phi=jnp.asarray(0.0),
        q_v=jnp.full(2, q_v),
        r_vel=jnp.full(2, r_vel),
        r_heading=jnp.asarray(r_heading),
        compass_bias_walk=jnp.asarray(walk),
        compass_bias_std=jnp.asarray(b_std),
    )
    rows = [np.eye(n)[2:4]]  # the DVL reads vx, vy
    r_diag = [r_vel**2] * 2
    if compass_bias:
        rows.append(np.eye(n)[4:5])  # the compass reads phi + b: b after subtracting phi
        r_diag.append(r_heading**2)
    h_nav = np.vstack(rows)
    h_fix = np.eye(n)[:2]
    zs = []
    for d, z, fx, cz in zip(dvl, fixes, has_fix, compass, strict=True):
        nav = np.concatenate([d, [cz - phi]]) if compass_bias else d
        zs.append(np.concatenate([nav, z]) if fx else nav)
    problem = {
        "x0": x,
        "P0": p0,
        "F_list": [f] * steps,
        "Q_list": [q] * steps,
        "H_list": [np.vstack([h_nav, h_fix]) if fx else h_nav for fx in has_fix],
        "R_list": [np.diag(r_diag + [fix_std**2] * 2 * fx) for fx in has_fix],
        "z_list": zs,
    }
    pose0 = np.array([x[0], x[1], phi, x[2], x[3]])
    return inputs, noise, pose0, std0, problem


@pytest.mark.parametrize("compass_bias", [False, True])
def test_the_smoothed_track_is_the_rts_smoother_on_a_linear_gaussian_case(compass_bias):
    inputs, noise, pose0, std0, problem = _linear_nav_problem(compass_bias=compass_bias)
    params = ekf.default_params(jnp.float64)._replace(noise=noise)
    model = NavModel(compass_bias=compass_bias)
    options = FilterOptions(model=model)
    b0 = ekf.init_belief(
        jnp.asarray(pose0), jnp.asarray(std0), 1, dtype=jnp.float64, model=model, noise=noise
    )
    _, out = ekf.run_filter(params, b0, inputs, options)
    want = ref.kalman_rts(**problem)
    keep = [0, 1, 3, 4, 5][: len(problem["x0"])]  # x, y, vx, vy (, b); phi stays exactly
    mean, _ = smoother.nav_track(out)
    # the causal filter is the reference's forward pass ...
    np.testing.assert_allclose(mean[:, keep], want["filtered_means"], rtol=0, atol=1e-9)
    # ... and the smoothed track its RTS smoother
    got = smoother.smooth(params, inputs, out, options)
    np.testing.assert_allclose(got.mean[:, keep], want["smoothed_means"], rtol=0, atol=1e-9)
    cov = np.asarray(got.cov)[:, keep][:, :, keep]
    np.testing.assert_allclose(cov, want["smoothed_covs"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.mean[:, 2], pose0[2], rtol=0, atol=1e-15)
    assert got.mean.shape == (inputs.dt.shape[0], model.nav_dim)


def _ate(path, truth):
    rows = np.loadtxt(path)
    t, xy = rows[:, 0], rows[:, 1:3]
    gx = np.interp(t, truth["t"], truth["x"])
    gy = np.interp(t, truth["t"], truth["y"])
    return float(np.sqrt(np.mean((xy[:, 0] - gx) ** 2 + (xy[:, 1] - gy) ** 2)))


@pytest.mark.parametrize(("scenario", "seeds"), [("one_loop", (2, 3, 4)), ("three_loops", (2, 3))])
def test_run_smooth_writes_a_smoothed_track_more_accurate_than_the_causal_one(
    tmp_path, scenario, seeds
):
    """``jaxslam run --smooth`` on simulated missions: trajectory_smoothed.tum beside
    trajectory.tum with the same stamps, its ATE over the missions (computed here from the
    files and groundtruth.tum) below the causal one, and report.json's smoothed score the
    file's."""
    logs = []
    for seed in seeds:
        d = tmp_path / f"{scenario}{seed}"
        args = ["simulate", "--scenario", scenario, "--seed", str(seed), "--out", str(d)]
        assert cli.main(args) == 0
        logs.append(str(d))
    out = tmp_path / "out"
    assert cli.main(["run", *logs, "--out", str(out), "--smooth"]) == 0
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(folders) == len(seeds)
    causal, smoothed = [], []
    for folder in folders:
        truth = np.genfromtxt(folder / "groundtruth.tum")
        truth = {"t": truth[:, 0], "x": truth[:, 1], "y": truth[:, 2]}
        causal.append(_ate(folder / "trajectory.tum", truth))
        smoothed.append(_ate(folder / "trajectory_smoothed.tum", truth))
        report = json.loads((folder / "report.json").read_text())
        np.testing.assert_allclose(report["smoothed"]["ate_rmse"], smoothed[-1], rtol=0.05)
        rows_c = np.loadtxt(folder / "trajectory.tum")
        rows_s = np.loadtxt(folder / "trajectory_smoothed.tum")
        np.testing.assert_array_equal(rows_c[:, 0], rows_s[:, 0])
        np.testing.assert_array_equal(rows_c[0], rows_s[0])  # the same initial state
    assert np.mean(smoothed) < np.mean(causal), (smoothed, causal)


def test_run_without_smooth_writes_no_smoothed_track(tmp_path):
    d = tmp_path / "log"
    assert cli.main(["simulate", "--scenario", "no_loop", "--out", str(d)]) == 0
    assert cli.main(["run", str(d), "--out", str(tmp_path / "out")]) == 0
    folder = next((tmp_path / "out").iterdir())
    assert not (folder / "trajectory_smoothed.tum").exists()
    assert "smoothed" not in json.loads((folder / "report.json").read_text())


def test_smooth_maps_over_logs_with_vmap():
    inputs, noise, pose0, std0, _ = _linear_nav_problem(steps=30)
    params = ekf.default_params(jnp.float64)._replace(noise=noise)
    b0 = ekf.init_belief(jnp.asarray(pose0), jnp.asarray(std0), 1, dtype=jnp.float64)
    _, out = ekf.run_filter(params, b0, inputs)
    one = smoother.smooth(params, inputs, out, FilterOptions())
    stack = jax.tree.map(lambda a: jnp.stack([a, a]), (inputs, out))
    two = jax.vmap(smoother.smooth, in_axes=(None, 0, 0, None))(params, *stack, FilterOptions())
    np.testing.assert_allclose(two.mean[1], one.mean, rtol=0, atol=1e-12)
    assert two.mean.shape == (2, 30, 5) and two.cov.shape == (2, 30, 5, 5)
