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


def _joint_update(x, P, nu, H, R, wrap_rows=()):
    """One EKF update for a batch: x (B, n), P (B, n, n), nu (B, r), H (B, r, n), R (B, r, r).

    Rows a mission does not use carry H = 0, nu = 0 and R = 1, which changes nothing. The
    Joseph form is written with P H^T so that it costs O(r n^2), not O(n^3):
    (I - KH) P (I - KH)^T + K R K^T = P - K (PH^T)^T - (PH^T) K^T + K S K^T.
    """
    PHt = P @ np.swapaxes(H, 1, 2)
    S = H @ PHt + R
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, 1, 2)), 1, 2)
    KPHt = K @ np.swapaxes(PHt, 1, 2)
    P = P - KPHt - np.swapaxes(KPHt, 1, 2) + K @ S @ np.swapaxes(K, 1, 2)
    x = x + (K @ nu[..., None])[..., 0]
    x[:, 2] = _wrap(x[:, 2])
    return x, P


def batched_reference(batch: dict, noise: dict, capacity=None):
    """The tests' float64 reference model (same order: predict, nav update, joint sonar update
    of mapped landmarks, then new landmarks one by one) vectorized over a batch of missions.

    ``batch``: the arrays ``x0``, ``P0``, ``dt``, ``u``, ``compass``, ``compass_count``, ``dvl``,
    ``dvl_count``, ``z``, ``ids`` (and optionally ``valid``, default every return), each with
    a leading batch axis B, as :func:`jaxslam.benchmark.stack` gives them; ids are known
    landmark ids < capacity, and the state has a fixed slot per id (slot = id) with an active
    mask, so all missions share one array of ``capacity`` slots (default: the
    largest id + 1; pass the jaxslam run's N_max when timing against it, so both carry the same
    state size). Plain numpy float64, batched matmuls: the way a numpy user would run many
    missions at once. Returns the final means (B, 5 + 2 * capacity) and covariances.
    """
    ids = batch["ids"]
    valid = batch.get("valid", np.ones(ids.shape, bool))
    B, T, M = ids.shape
    cap = int(ids.max()) + 1 if capacity is None else int(capacity)
    if cap <= int(ids.max()):
        raise ValueError(f"capacity {cap} is too small for landmark id {int(ids.max())}")
    n = 5 + 2 * cap
    x = np.zeros((B, n))
    x[:, :5] = batch["x0"]
    P = np.zeros((B, n, n))
    P[:, :5, :5] = batch["P0"]
    active = np.zeros((B, cap), bool)
    q = np.concatenate([noise["q_xy"] ** 2, [noise["q_phi"] ** 2], noise["q_v"] ** 2])
    R_rb = np.diag([noise["r_range"] ** 2, noise["r_bearing"] ** 2])
    for k in range(T):
        x, P = _batch_predict(x, P, batch["dt"][:, k], batch["u"][:, k], q)
        cc, vc = batch["compass_count"][:, k], batch["dvl_count"][:, k]
        if np.any(cc > 0) or np.any(vc > 0):
            x, P = _batch_nav_update(
                x, P, batch["compass"][:, k], cc, batch["dvl"][:, k], vc, noise
            )
        lid = ids[:, k]
        ok = valid[:, k] & (lid >= 0)
        slot = np.maximum(lid, 0)
        mapped = ok & active[np.arange(B)[:, None], slot]
        if mapped.any():  # returns of landmarks mapped before this step, jointly
            x, P = _batch_sonar_update(x, P, batch["z"][:, k], slot, mapped, R_rb)
        for m in range(M):  # new landmarks, one by one from the updated state
            _batch_add_landmark(x, P, active, batch["z"][:, k, m], slot[:, m], ok[:, m], R_rb)
    return x, P


def _batch_predict(x, P, h, u, q):
    """Eq. (2) and the covariance prediction, on every mission of the batch, in place (the
    arrays are the caller's own: a copy of P would cost as much as the prediction)."""
    B = x.shape[0]
    ax, ay, w = u[:, 0], u[:, 1], u[:, 2]
    phi, vx, vy = x[:, 2], x[:, 3], x[:, 4]
    c, s = np.cos(phi), np.sin(phi)
    a = vx * h + 0.5 * ax * h * h
    b = vy * h + 0.5 * ay * h * h
    F = np.broadcast_to(np.eye(5), (B, 5, 5)).copy()
    F[:, 0, 2], F[:, 0, 3], F[:, 0, 4] = -a * s - b * c, h * c, -h * s
    F[:, 1, 2], F[:, 1, 3], F[:, 1, 4] = a * c - b * s, h * s, h * c
    x[:, 0] += a * c - b * s
    x[:, 1] += a * s + b * c
    x[:, 2] = _wrap(phi + w * h)
    x[:, 3] += ax * h
    x[:, 4] += ay * h
    P[:, :5, :] = F @ P[:, :5, :]
    P[:, :, :5] = P[:, :, :5] @ np.swapaxes(F, 1, 2)
    P[:, :5, :5] += q * h[:, None, None] * np.eye(5)
    return x, P


def _batch_nav_update(x, P, compass, cc, dvl, vc, noise):
    """Compass (row 2) and DVL (rows 3 and 4) jointly; rows without a reading masked."""
    B, n = P.shape[:2]
    H = np.zeros((B, 3, n))
    H[:, 0, 2] = cc > 0
    H[:, 1, 3] = vc > 0
    H[:, 2, 4] = vc > 0
    nu = np.stack([_wrap(compass - x[:, 2]), *(dvl.T - x[:, 3:5].T)], 1)
    nu *= H.sum(axis=2)
    var = np.stack(
        [
            noise["r_heading"] ** 2 / np.maximum(cc, 1),
            noise["r_vel"][0] ** 2 / np.maximum(vc, 1),
            noise["r_vel"][1] ** 2 / np.maximum(vc, 1),
        ],
        1,
    )
    var = np.where(H.sum(axis=2) > 0, var, 1.0)
    return _joint_update(x, P, nu, H, var[:, :, None] * np.eye(3))


def _batch_sonar_update(x, P, z, slot, mapped, R_rb):
    """The joint range/bearing update of the returns of mapped landmarks (others masked)."""
    B, n = P.shape[:2]
    M = slot.shape[1]
    rows = np.arange(B)
    H = np.zeros((B, 2 * M, n))
    nu = np.zeros((B, 2 * M))
    R = np.broadcast_to(np.eye(2 * M), (B, 2 * M, 2 * M)).copy()
    for m in range(M):
        c0 = 5 + 2 * slot[:, m]
        mx, my = x[rows, c0], x[rows, c0 + 1]
        dx, dy = mx - x[:, 0], my - x[:, 1]
        qq = np.maximum(dx * dx + dy * dy, 1e-12)
        r = np.sqrt(qq)
        use = mapped[:, m].astype(float)
        Hp = np.stack([[-dx / r, -dy / r, 0 * r], [dy / qq, -dx / qq, -np.ones(B)]])
        Hm = np.stack([[dx / r, dy / r], [-dy / qq, dx / qq]])
        H[:, 2 * m : 2 * m + 2, :3] = np.moveaxis(Hp, 2, 0) * use[:, None, None]
        for i in range(2):
            for j in range(2):
                H[rows, 2 * m + i, c0 + j] = Hm[i, j] * use
        nu[:, 2 * m] = (z[:, m, 0] - r) * use
        nu[:, 2 * m + 1] = _wrap(z[:, m, 1] - (np.arctan2(dy, dx) - x[:, 2])) * use
        R[:, 2 * m : 2 * m + 2, 2 * m : 2 * m + 2] = np.where(
            mapped[:, m, None, None], R_rb, np.eye(2)
        )
    return _joint_update(x, P, nu, H, R)


def _batch_add_landmark(x, P, active, z, slot, ok, R_rb):
    """Initialise, in place, the landmark of return ``z`` where it is ``ok`` and not mapped."""
    new = ok & ~active[np.arange(x.shape[0]), slot]
    if not new.any():
        return
    bi = np.flatnonzero(new)
    c0 = 5 + 2 * slot[new]
    r, brg = z[new, 0], z[new, 1]
    ang = x[bi, 2] + brg
    ca, sa = np.cos(ang), np.sin(ang)
    x[bi, c0] = x[bi, 0] + r * ca
    x[bi, c0 + 1] = x[bi, 1] + r * sa
    Gx = np.zeros((bi.size, 2, 3))
    Gx[:, 0, 0] = Gx[:, 1, 1] = 1.0
    Gx[:, 0, 2], Gx[:, 1, 2] = -r * sa, r * ca
    Gz = np.stack([np.stack([ca, -r * sa], 1), np.stack([sa, r * ca], 1)], 1)
    act = np.repeat(active[bi], 2, axis=1)
    mask = np.concatenate([np.ones((bi.size, 5), bool), act], 1)
    cross = (Gx @ P[bi, :3, :]) * mask[:, None, :]
    P_ll = Gx @ P[bi, :3, :3] @ np.swapaxes(Gx, 1, 2) + Gz @ R_rb @ np.swapaxes(Gz, 1, 2)
    for i in range(2):
        P[bi, c0 + i, :] = cross[:, i]
        P[bi, :, c0 + i] = cross[:, i]
    for i in range(2):
        for j in range(2):
            P[bi, c0 + i, c0 + j] = P_ll[:, i, j]
    active[bi, slot[new]] = True
