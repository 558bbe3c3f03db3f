"""A dense textbook EKF-SLAM in numpy, the way most tutorial code does it (benchmark peer).

Full-state Jacobians and dense O(n^3) products for every predict and update, the state grown by
appending each new landmark (as in PythonRobotics' EKF-SLAM). Same model and update order as
jaxslam (known association), so its cost, not its answer, is what the benchmark compares.
"""

from __future__ import annotations

import numpy as np


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def dense_ekf_slam(x0, P0, dt, u, z, valid, ids, q_diag, r_diag):
    """Run over T steps; z (T, M, 2), ids (T, M); returns the final mean."""
    x = np.array(x0, float)
    P = np.array(P0, float)
    slots: dict[int, int] = {}
    for k in range(len(dt)):
        n = x.size
        h = dt[k]
        ax, ay, w = u[k]
        _, _, phi, vx, vy = x[:5]
        c, s = np.cos(phi), np.sin(phi)
        a = vx * h + 0.5 * ax * h * h
        b = vy * h + 0.5 * ay * h * h
        F = np.eye(n)
        F[0, 2], F[0, 3], F[0, 4] = -a * s - b * c, h * c, -h * s
        F[1, 2], F[1, 3], F[1, 4] = a * c - b * s, h * s, h * c
        x[:5] = [
            x[0] + a * c - b * s,
            x[1] + a * s + b * c,
            _wrap(phi + w * h),
            vx + ax * h,
            vy + ay * h,
        ]
        Q = np.zeros((n, n))
        Q[:5, :5] = np.diag(q_diag * h)
        P = F @ P @ F.T + Q
        for m in range(z.shape[1]):
            if not valid[k, m] or ids[k, m] < 0:
                continue
            r, brg = z[k, m]
            if ids[k, m] not in slots:  # augment
                slots[int(ids[k, m])] = x.size
                ang = x[2] + brg
                x = np.concatenate([x, [x[0] + r * np.cos(ang), x[1] + r * np.sin(ang)]])
                n2 = x.size
                G = np.zeros((2, n2 - 2))
                G[:, :3] = [[1, 0, -r * np.sin(ang)], [0, 1, r * np.cos(ang)]]
                Gz = np.array([[np.cos(ang), -r * np.sin(ang)], [np.sin(ang), r * np.cos(ang)]])
                Pn = np.zeros((n2, n2))
                Pn[:-2, :-2] = P
                Pn[-2:, :-2] = G @ P
                Pn[:-2, -2:] = (G @ P).T
                Pn[-2:, -2:] = G @ P @ G.T + Gz @ np.diag(r_diag) @ Gz.T
                P = Pn
                continue
            j = slots[int(ids[k, m])]
            dx, dy = x[j] - x[0], x[j + 1] - x[1]
            q = dx * dx + dy * dy
            sq = np.sqrt(q)
            H = np.zeros((2, x.size))
            H[:, :3] = [[-dx / sq, -dy / sq, 0], [dy / q, -dx / q, -1]]
            H[:, j : j + 2] = [[dx / sq, dy / sq], [-dy / q, dx / q]]
            nu = np.array([r - sq, _wrap(brg - (np.arctan2(dy, dx) - x[2]))])
            S = H @ P @ H.T + np.diag(r_diag)
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ nu
            x[2] = _wrap(x[2])
            P = (np.eye(x.size) - K @ H) @ P
    return x


def dynamax_ekf(ms: dict, n_landmarks: int, q_diag, r_sonar, r_nav, dtype):
    """dynamax's ``extended_kalman_filter`` on the same model and data (known association).

    dynamax has a fixed state, so every landmark is in it from the start (at its first
    observation, with a large covariance); the emission stacks the step's M returns (ids
    passed as inputs) and the compass/DVL triple. dynamax's Jacobians and products are dense
    over the whole state. Returns a jitted zero-argument function (the benchmark times it),
    or None when dynamax is not installed (``pip install -e '.[bench]'``).
    """
    try:
        import jax
        import jax.numpy as jnp
        from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter
    except ImportError:
        return None
    from jaxslam import models

    steps, m = ms["ids"].shape
    n = 5 + 2 * n_landmarks
    first = {}
    for k in range(steps):
        for j in range(m):
            first.setdefault(int(ms["ids"][k, j]), (k, j))
    lm0 = np.zeros((n_landmarks, 2))
    for i, (k, j) in first.items():
        r, b = ms["z"][k, j]
        lm0[i] = [20 * np.cos(0.0) + r * np.cos(np.pi / 2 + b), r * np.sin(np.pi / 2 + b)]
    mean0 = np.concatenate([ms["x0"], lm0.reshape(-1)])
    cov0 = np.diag(np.concatenate([np.diag(ms["P0"]), np.full(2 * n_landmarks, 100.0)]))

    def dynamics(z, u):
        pose = models.motion(z[:5], u[:3], u[3])
        return z.at[:5].set(pose)

    def emission(z, u):
        ids = u[4:].astype(jnp.int32)
        lms = z[5:].reshape(n_landmarks, 2)[ids]
        rb = jax.vmap(models.sonar, (None, 0))(z[:3], lms).reshape(-1)
        return jnp.concatenate([rb, z[2:5]])

    q = np.zeros(n)
    q[:5] = q_diag * ms["dt"][0]
    r = np.concatenate([np.tile(r_sonar, m), r_nav])
    params = ParamsNLGSSM(
        initial_mean=jnp.asarray(mean0, dtype),
        initial_covariance=jnp.asarray(cov0, dtype),
        dynamics_function=dynamics,
        dynamics_covariance=jnp.asarray(np.diag(q), dtype),
        emission_function=emission,
        emission_covariance=jnp.asarray(np.diag(r), dtype),
    )
    emissions = np.concatenate(
        [ms["z"].reshape(steps, -1), ms["compass"][:, None], ms["dvl"]], axis=1
    )
    inputs = np.concatenate([ms["u"], ms["dt"][:, None], ms["ids"].astype(float)], axis=1)
    emissions = jnp.asarray(emissions, dtype)
    inputs = jnp.asarray(inputs, dtype)
    run = jax.jit(
        lambda e, i: (
            extended_kalman_filter(
                params, e, inputs=i, output_fields=["filtered_means"]
            ).filtered_means
        )
    )
    return lambda: run(emissions, inputs)
