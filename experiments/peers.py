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
