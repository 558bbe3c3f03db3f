"""Independent dense numpy float64 reference Kalman filter and Rauch-Tung-Striebel smoother.

Nothing here depends on jax or on the library under test. Linear-Gaussian model, k = 0..T-1,
with x_{-1} = x0, P_{-1} = P0:

    predict:  xp_k = F_k x_{k-1},  Pp_k = F_k P_{k-1} F_k' + Q_k
    update:   S = H_k Pp_k H_k' + R_k,  K = Pp_k H_k' S^-1,
              x_k = xp_k + K (z_k - H_k xp_k),
              P_k = (I - K H_k) Pp_k (I - K H_k)' + K R_k K'     (Joseph form)
              (x_k = xp_k, P_k = Pp_k when z_k is None or has no rows)
    smooth:   xs_{T-1} = x_{T-1},  Ps_{T-1} = P_{T-1};  for k = T-2..0:
              G_k = P_k F_{k+1}' Pp_{k+1}^-1
              xs_k = x_k + G_k (xs_{k+1} - xp_{k+1})
              Ps_k = P_k + G_k (Ps_{k+1} - Pp_{k+1}) G_k'
"""

import numpy as np


def _sym(A):
    return 0.5 * (A + A.T)


def kalman_rts(x0, P0, F_list, Q_list, H_list, R_list, z_list):
    """Kalman filter then RTS smoother (see the module docstring).

    Returns a dict of arrays: "filtered_means" (T, n), "filtered_covs" (T, n, n),
    "predicted_means", "predicted_covs", "smoothed_means", "smoothed_covs" (same shapes).
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    P = np.asarray(P0, dtype=np.float64).copy()
    n = x.shape[0]
    T = len(F_list)
    xf = np.zeros((T, n))
    Pf = np.zeros((T, n, n))
    xp = np.zeros((T, n))
    Pp = np.zeros((T, n, n))

    for k in range(T):
        F = np.asarray(F_list[k], dtype=np.float64)
        Q = np.asarray(Q_list[k], dtype=np.float64)
        x = F @ x
        P = _sym(F @ P @ F.T + Q)
        xp[k], Pp[k] = x, P
        z = z_list[k]
        if z is not None and np.size(z) > 0:
            z = np.asarray(z, dtype=np.float64).reshape(-1)
            H = np.asarray(H_list[k], dtype=np.float64).reshape(z.shape[0], n)
            R = np.asarray(R_list[k], dtype=np.float64).reshape(z.shape[0], z.shape[0])
            S = _sym(H @ P @ H.T + R)
            K = np.linalg.solve(S, H @ P).T
            x = x + K @ (z - H @ x)
            A = np.eye(n) - K @ H
            P = _sym(A @ P @ A.T + K @ R @ K.T)
        xf[k], Pf[k] = x, P

    xs = xf.copy()
    Ps = Pf.copy()
    for k in range(T - 2, -1, -1):
        F_next = np.asarray(F_list[k + 1], dtype=np.float64)
        # G = P_k F' Pp^-1  <=>  G' = Pp^-1 F P_k (Pp, P_k symmetric)
        G = np.linalg.solve(Pp[k + 1], F_next @ Pf[k]).T
        xs[k] = xf[k] + G @ (xs[k + 1] - xp[k + 1])
        Ps[k] = _sym(Pf[k] + G @ (Ps[k + 1] - Pp[k + 1]) @ G.T)

    return {
        "filtered_means": xf,
        "filtered_covs": Pf,
        "predicted_means": xp,
        "predicted_covs": Pp,
        "smoothed_means": xs,
        "smoothed_covs": Ps,
    }


def _random_spd(rng, n, scale, floor):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n) + floor * np.eye(n)


def random_linear_system(rng, n, T, m, missing=0.0):
    """A well-conditioned random linear-Gaussian problem, sampled from its own model.

    F_k = I + 0.1 A_k / sqrt(n) (A_k standard normal), Q_k and R_k SPD with eigenvalues bounded
    away from zero, H_k (m, n) standard normal, x_true_0 ~ N(x0, P0) propagated through the
    model, z_k = H_k x_true_k + r_k, r_k ~ N(0, R_k); each z_k is None with probability
    ``missing`` (never z_0 or z_{T-1}). Returns the keyword arguments of :func:`kalman_rts`.
    """
    x0 = rng.standard_normal(n)
    P0 = _random_spd(rng, n, 1.0, 0.5)
    F_list, Q_list, H_list, R_list, z_list = [], [], [], [], []
    x_true = rng.multivariate_normal(x0, P0)
    for k in range(T):
        F = np.eye(n) + 0.1 * rng.standard_normal((n, n)) / np.sqrt(n)
        Q = _random_spd(rng, n, 0.05, 0.01)
        H = rng.standard_normal((m, n))
        R = _random_spd(rng, m, 0.2, 0.05)
        x_true = F @ x_true + rng.multivariate_normal(np.zeros(n), Q)
        z = H @ x_true + rng.multivariate_normal(np.zeros(m), R)
        if 0 < k < T - 1 and rng.random() < missing:
            z = None
        F_list.append(F)
        Q_list.append(Q)
        H_list.append(H)
        R_list.append(R)
        z_list.append(z)
    return {
        "x0": x0,
        "P0": P0,
        "F_list": F_list,
        "Q_list": Q_list,
        "H_list": H_list,
        "R_list": R_list,
        "z_list": z_list,
    }
