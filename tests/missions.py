"""Small hand-made missions for tests (plain numpy, independent of jaxslam.sim)."""

import jax.numpy as jnp
import numpy as np

from jaxslam.contracts import StepInputs, step_inputs


def random_mission(seed=0, steps=60, m=3, n_landmarks=8, dt=0.2, clutter=0.1, nav_every=2):
    """A vehicle circling a field of landmarks; returns a dict of reference-format arrays."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * dt
    u = np.stack(
        [0.05 * np.sin(0.3 * t), 0.02 * np.cos(0.2 * t), 0.15 + 0.05 * np.sin(0.1 * t)], axis=1
    )
    pose = np.array([0.0, 0.0, 0.3, 1.0, 0.1])
    poses = []
    for k in range(steps):
        ax, ay, w = u[k]
        x, y, phi, vx, vy = pose
        a = vx * dt + 0.5 * ax * dt**2
        b = vy * dt + 0.5 * ay * dt**2
        pose = np.array(
            [
                x + a * np.cos(phi) - b * np.sin(phi),
                y + a * np.sin(phi) + b * np.cos(phi),
                phi + w * dt,
                vx + ax * dt,
                vy + ay * dt,
            ]
        )
        poses.append(pose)
    poses = np.array(poses)
    landmarks = rng.uniform(-8, 8, size=(n_landmarks, 2)) + poses[:, :2].mean(0)
    sr = np.zeros((steps, m))
    sb = np.zeros((steps, m))
    sid = np.full((steps, m), -1)
    valid = np.zeros((steps, m), bool)
    for k in range(steps):
        order = rng.permutation(n_landmarks)[:m]
        for j, lm in enumerate(order):
            if rng.random() < clutter:
                sr[k, j], sb[k, j] = rng.uniform(1, 10), rng.uniform(-1, 1)
                valid[k, j] = rng.random() < 0.8
                continue
            if rng.random() < 0.2:
                continue
            d = landmarks[lm] - poses[k, :2]
            sr[k, j] = np.hypot(*d) + 0.05 * rng.standard_normal()
            sb[k, j] = np.arctan2(d[1], d[0]) - poses[k, 2] + 0.01 * rng.standard_normal()
            sb[k, j] = (sb[k, j] + np.pi) % (2 * np.pi) - np.pi
            sid[k, j] = lm
            valid[k, j] = True
    compass_count = np.where(np.arange(steps) % nav_every == 0, 1 + (np.arange(steps) % 3 == 0), 0)
    dvl_count = np.where(np.arange(steps) % 3 == 1, 1, 0)
    return dict(
        x0=np.array([0.0, 0.0, 0.3, 1.0, 0.1]),
        P0=np.diag([0.1, 0.1, 0.01, 0.01, 0.01]) ** 2,
        dt=np.full(steps, dt),
        u=u + 0.01 * rng.standard_normal(u.shape),
        compass=(poses[:, 2] + 0.01 * rng.standard_normal(steps) + np.pi) % (2 * np.pi) - np.pi,
        compass_count=compass_count,
        dvl=poses[:, 3:5] + 0.02 * rng.standard_normal((steps, 2)),
        dvl_count=dvl_count,
        sonar_range=sr,
        sonar_bearing=sb,
        sonar_id=sid,
        sonar_valid=valid,
        poses=poses,
        landmarks=landmarks,
    )


def to_inputs(mission, dtype=jnp.float64, fixes=False) -> StepInputs:
    """The mission's StepInputs; ``fixes``: with its position fixes (``fix``, ``fix_std``,
    ``fix_count``), else none."""
    kw = {k: mission[k] for k in ("fix", "fix_std", "fix_count")} if fixes else {}
    return step_inputs(
        jnp.asarray(mission["dt"], dtype),
        mission["u"],
        compass=mission["compass"],
        compass_count=mission["compass_count"],
        dvl=mission["dvl"],
        dvl_count=mission["dvl_count"],
        sonar=np.stack([mission["sonar_range"], mission["sonar_bearing"]], axis=-1),
        sonar_valid=mission["sonar_valid"],
        sonar_id=mission["sonar_id"],
        **kw,
    )
