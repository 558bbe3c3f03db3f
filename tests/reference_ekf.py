"""Independent dense numpy float64 reference for the EKF-SLAM model (paper eqs. 2, 3, 4).

Plain Python loops, dense matrices and hand-derived analytic Jacobians; the state vector
grows as landmarks are added. Nothing here depends on jax or on the library under test.

Beyond the paper (optional, issue 20): bias states after the pose, in the order of
:data:`BIAS_ORDER` (each only when enabled) and before the landmarks:

- ``gyro_bias`` b_w [rad/s]: phi += (w - b_w) dt in eq. (2); random walk ``gyro_bias_walk``;
- ``compass_bias`` b_c [rad]: the compass reads phi + b_c; walk ``compass_bias_walk``;
- ``dvl_scale`` s and ``dvl_misalignment`` m [rad]: the DVL reads (1 + s) R(m) [vx, vy],
  R(m) = [[cos m, -sin m], [sin m, cos m]]; walk ``dvl_scale_walk``, m constant. With either
  of them on, the velocity entries of the state are the velocity the DVL sees, u = (1 + s)
  R(m) [vx, vy] (so the DVL reads u), the position moves with the body velocity R(m)^T u /
  (1 + s), and u moves by the IMU's [ax, ay] dt (the scale is seen through the position only);

initial means 0 and covariance diag(``*_std``^2), uncorrelated with the pose; and position
fixes z = [x, y] + v, v ~ N(0, fix_std^2 / fix_count I2), fused after the compass/DVL update
and before the sonar returns.
"""

import statistics

import numpy as np

TWO_PI = 2.0 * np.pi
POSE_DIM = 5
# The bias states, in the order they follow the pose in the state vector (when enabled).
BIAS_ORDER = ("gyro_bias", "compass_bias", "dvl_scale", "dvl_misalignment")
# Each bias state's random-walk density and initial standard deviation (noise dict keys).
BIAS_WALK = {
    "gyro_bias": "gyro_bias_walk",
    "compass_bias": "compass_bias_walk",
    "dvl_scale": "dvl_scale_walk",
    "dvl_misalignment": None,  # constant
}
BIAS_STD = {name: f"{name}_std" for name in BIAS_ORDER}


def bias_names(model):
    """The enabled bias states in state order: ``model`` is None (none), a dict
    {name: bool} or a tuple/list of names."""
    if model is None:
        return ()
    if isinstance(model, dict):
        unknown = set(model) - set(BIAS_ORDER)
        enabled = {name for name, on in model.items() if on}
    else:
        unknown = set(model) - set(BIAS_ORDER)
        enabled = set(model)
    if unknown:
        raise ValueError(f"unknown bias states {sorted(unknown)}")
    return tuple(name for name in BIAS_ORDER if name in enabled)


def bias_index(names, name):
    """State index of bias ``name`` among the enabled ``names`` (None if not enabled)."""
    return POSE_DIM + names.index(name) if name in names else None


def wrap_angle(a):
    """Wrap an angle (scalar or array) into [-pi, pi)."""
    w = ((a + np.pi) % TWO_PI) - np.pi
    return np.where(w >= np.pi, w - TWO_PI, w)


def predict_pose(pose, dt, ax, ay, w):
    """Eq. (2) with zero noise; returns the new pose (phi wrapped) and its 5x5 Jacobian F."""
    x, y, phi, vx, vy = (float(v) for v in pose)
    c, s = np.cos(phi), np.sin(phi)
    a = vx * dt + 0.5 * ax * dt * dt
    b = vy * dt + 0.5 * ay * dt * dt
    new = np.array(
        [
            x + a * c - b * s,
            y + a * s + b * c,
            wrap_angle(phi + w * dt),
            vx + ax * dt,
            vy + ay * dt,
        ]
    )
    F = np.eye(5)
    F[0, 2] = -a * s - b * c
    F[0, 3] = dt * c
    F[0, 4] = -dt * s
    F[1, 2] = a * c - b * s
    F[1, 3] = dt * s
    F[1, 4] = dt * c
    return new, F


def predict_nav(nav, dt, ax, ay, w, names=()):
    """Eq. (2) with the gyro bias: the pose and bias block ``nav`` (5 + len(names)) predicted
    over ``dt`` (biases constant) and its Jacobian (square, the size of ``nav``)."""
    nav = np.asarray(nav, dtype=np.float64)
    ig = bias_index(names, "gyro_bias")
    b_w = float(nav[ig]) if ig is not None else 0.0
    i_s = bias_index(names, "dvl_scale")
    i_m = bias_index(names, "dvl_misalignment")
    w = w - b_w if ig is not None else w
    if i_s is None and i_m is None:
        pose, F5 = predict_pose(nav[:POSE_DIM], dt, ax, ay, w)
        new = nav.copy()
        new[:POSE_DIM] = pose
        F = np.eye(len(nav))
        F[:POSE_DIM, :POSE_DIM] = F5
    else:  # the velocity entries are u = (1 + s) R(m) v_body
        g = 1.0 + float(nav[i_s]) if i_s is not None else 1.0
        m = float(nav[i_m]) if i_m is not None else 0.0
        c, sn = np.cos(m), np.sin(m)
        rot = np.array([[c, -sn], [sn, c]])
        drot = np.array([[-sn, -c], [c, -sn]])  # d R / d m
        u = nav[3:5].copy()
        body = rot.T @ u / g
        pose, F5 = predict_pose(np.concatenate([nav[:3], body]), dt, ax, ay, w)
        new = nav.copy()
        new[:3] = pose[:3]
        new[3:5] = u + np.array([ax, ay]) * dt
        F = np.eye(len(nav))
        F[:3, :3] = F5[:3, :3]
        dpos_dbody = F5[:3, 3:5]
        F[:3, 3:5] = dpos_dbody @ (rot.T / g)
        if i_s is not None:
            F[:3, i_s] = dpos_dbody @ (-body / g)
        if i_m is not None:
            F[:3, i_m] = dpos_dbody @ (drot.T @ u / g)
    if ig is not None:
        F[2, ig] = -dt
    return new, F


def compass_model(nav, names=()):
    """Predicted compass reading phi (+ b_c) and its Jacobian row w.r.t. ``nav``."""
    nav = np.asarray(nav, dtype=np.float64)
    H = np.zeros(len(nav))
    H[2] = 1.0
    h = float(nav[2])
    ic = bias_index(names, "compass_bias")
    if ic is not None:
        h = h + float(nav[ic])
        H[ic] = 1.0
    return h, H


def dvl_model(nav, names=()):
    """Predicted DVL reading and its 2 x len(nav) Jacobian: the velocity entries, which are
    [vx, vy] without DVL scale and misalignment states and u = (1 + s) R(m) [vx, vy] with
    them (see :func:`predict_nav`)."""
    nav = np.asarray(nav, dtype=np.float64)
    H = np.zeros((2, len(nav)))
    H[0, 3] = H[1, 4] = 1.0
    return nav[3:5].copy(), H


def range_bearing(pose, lm):
    """Eq. (3): predicted [range, wrapped bearing] and the 2x3 / 2x2 Jacobians w.r.t.
    (x, y, phi) and (mx, my)."""
    dx = float(lm[0]) - float(pose[0])
    dy = float(lm[1]) - float(pose[1])
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    h = np.array([r, wrap_angle(np.arctan2(dy, dx) - float(pose[2]))])
    Hp = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])
    Hm = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    return h, Hp, Hm


def init_landmark(pose, r, b):
    """Inverse observation: landmark position and Jacobians Gx (2x3, pose) and Gz (2x2, r/b)."""
    x, y, phi = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = np.cos(phi + b), np.sin(phi + b)
    lm = np.array([x + r * c, y + r * s])
    Gx = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
    Gz = np.array([[c, -r * s], [s, r * c]])
    return lm, Gx, Gz


def _ekf_update(x, P, nu, H, R):
    """Dense EKF update in Joseph form; returns (x, P, loglik contribution)."""
    S = H @ P @ H.T + R
    S_inv = np.linalg.inv(S)
    K = P @ H.T @ S_inv
    I_KH = np.eye(len(x)) - K @ H
    P = I_KH @ P @ I_KH.T + K @ R @ K.T
    x = x + K @ nu
    x[2] = wrap_angle(x[2])
    _, logdet = np.linalg.slogdet(TWO_PI * S)
    ll = -0.5 * (float(nu @ S_inv @ nu) + float(logdet))
    return x, P, ll


def run_reference(
    x0,
    P0,
    dt,
    u,
    compass,
    compass_count,
    dvl,
    dvl_count,
    sonar_range,
    sonar_bearing,
    sonar_id,
    sonar_valid,
    noise,
    fej=False,
    nav_gate_prob=None,
    nav_gate_streak=5,
    model=None,
    fix=None,
    fix_std=None,
    fix_count=None,
):
    """Returns a list (length T) of dicts {"x": mean (nd+2L,), "P": cov, "loglik": float,
    "landmark_ids": list of true ids in state order, "nis_compass", "nis_dvl", "nis_fix":
    each sensor's own NIS (0 if not fused)}, one per step after that step's updates
    (nd = 5 + the number of bias states).

    fej: first-estimates Jacobians (the motion Jacobian's heading column J (p(k+1|k) -
    p(k|k-1)) from the predicted positions; sonar Jacobians at this step's prediction and each
    landmark's initial estimate).
    nav_gate_prob: skip a compass or DVL reading whose own NIS exceeds the chi-square
    quantile (1 or 2 dof) of this probability, unless the last nav_gate_streak readings of
    that sensor all failed the gate (then it is taken until one passes).
    model: the enabled bias states (None: none, the paper's model; a dict {name: bool} or a
    tuple of names from BIAS_ORDER). x0/P0 may be the pose alone (5, 5x5): the bias states
    then start at 0 with covariance diag(noise[name + "_std"]^2); or the whole nav block.
    fix (T, 2), fix_std (T,), fix_count (T,): position fixes (count 0: none); None: none."""
    names = bias_names(model)
    nd = POSE_DIM + len(names)
    x = np.array(x0, dtype=np.float64).copy()
    P = np.array(P0, dtype=np.float64).copy()
    if len(x) == POSE_DIM and nd > POSE_DIM:
        x = np.concatenate([x, np.zeros(nd - POSE_DIM)])
        std = [float(noise[BIAS_STD[name]]) for name in names]
        P_aug = np.zeros((nd, nd))
        P_aug[:POSE_DIM, :POSE_DIM] = P
        P_aug[POSE_DIM:, POSE_DIM:] = np.diag(np.square(std))
        P = P_aug
    if len(x) != nd or P.shape != (nd, nd):
        raise ValueError(f"x0 {x.shape} / P0 {P.shape} do not fit the nav block of size {nd}")
    dt = np.asarray(dt, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    compass = np.asarray(compass, dtype=np.float64)
    compass_count = np.asarray(compass_count)
    dvl = np.asarray(dvl, dtype=np.float64)
    dvl_count = np.asarray(dvl_count)
    sonar_range = np.asarray(sonar_range, dtype=np.float64)
    sonar_bearing = np.asarray(sonar_bearing, dtype=np.float64)
    sonar_id = np.asarray(sonar_id)
    sonar_valid = np.asarray(sonar_valid, dtype=bool)
    T = dt.shape[0]
    if fix_count is None:
        fix_count = np.zeros(T, dtype=int)
    fix_count = np.asarray(fix_count)
    fix = np.zeros((T, 2)) if fix is None else np.asarray(fix, dtype=np.float64)
    fix_std = np.ones(T) if fix_std is None else np.asarray(fix_std, dtype=np.float64)

    q_xy = np.asarray(noise["q_xy"], dtype=np.float64)
    q_v = np.asarray(noise["q_v"], dtype=np.float64)
    q_phi = float(noise["q_phi"])
    r_range = float(noise["r_range"])
    r_bearing = float(noise["r_bearing"])
    r_heading = float(noise["r_heading"])
    r_vel = np.asarray(noise["r_vel"], dtype=np.float64)
    q_density = np.array([q_xy[0] ** 2, q_xy[1] ** 2, q_phi**2, q_v[0] ** 2, q_v[1] ** 2])
    walk = [0.0 if BIAS_WALK[name] is None else float(noise[BIAS_WALK[name]]) for name in names]
    q_density = np.concatenate([q_density, np.square(walk)])
    R_rb = np.diag([r_range**2, r_bearing**2])

    landmark_ids = []
    first_lm = []  # initial landmark estimates (fej)
    prior = x[:5].copy()  # the last prediction (fej)
    streak = [0, 0]  # consecutive gate rejections: compass, DVL
    out = []
    M = sonar_range.shape[1] if sonar_range.ndim == 2 else 0
    for k in range(T):
        loglik = 0.0
        nis = {"nis_compass": 0.0, "nis_dvl": 0.0, "nis_fix": 0.0}
        n = len(x)

        # 1. Predict (landmarks and, in the mean, biases are static).
        dtk = float(dt[k])
        uk = (float(u[k, 0]), float(u[k, 1]), float(u[k, 2]))
        nav_new, F = predict_nav(x[:nd], dtk, *uk, names)
        pose_new = nav_new[:5]
        if fej and dtk > 0:
            # heading column from the predicted positions: J (p(k+1|k) - p(k|k-1))
            F[0, 2] = -(pose_new[1] - prior[1])
            F[1, 2] = pose_new[0] - prior[0]
            prior = wrapped(pose_new)
        F_full = np.eye(n)
        F_full[:nd, :nd] = F
        Q_full = np.zeros((n, n))
        Q_full[:nd, :nd] = np.diag(q_density * dtk)
        P = F_full @ P @ F_full.T + Q_full
        x = x.copy()
        x[:nd] = nav_new

        # 2. Navigation update (compass heading, DVL body velocities), eq. (4).
        cc = int(compass_count[k])
        vc = int(dvl_count[k])
        if nav_gate_prob is not None:
            had = (cc > 0, vc > 0)
            forced = (streak[0] >= nav_gate_streak, streak[1] >= nav_gate_streak)
            cc2, vc2 = _nav_gate(
                x, P, cc, vc, compass[k], dvl[k], r_heading, r_vel, nav_gate_prob, names
            )
            passed = (cc2 > 0, vc2 > 0)
            cc = cc if forced[0] else cc2
            vc = vc if forced[1] else vc2
            for i in range(2):
                if had[i]:
                    streak[i] = 0 if passed[i] else streak[i] + 1
        if cc > 0 or vc > 0:
            z_parts, h_parts, H_rows, r_diag = [], [], [], []
            wrap_mask = []
            if cc > 0:
                h_c, H_c = compass_model(x[:nd], names)
                z_parts.append(float(compass[k]))
                h_parts.append(h_c)
                H_rows.append(H_c)
                r_diag.append(r_heading**2 / cc)
                wrap_mask.append(True)
                nis["nis_compass"] = _own_nis(
                    wrap_angle(float(compass[k]) - h_c), H_c[None], P[:nd, :nd], r_diag[-1:]
                )
            if vc > 0:
                h_v, H_v = dvl_model(x[:nd], names)
                for j in range(2):
                    z_parts.append(float(dvl[k, j]))
                    h_parts.append(h_v[j])
                    H_rows.append(H_v[j])
                    r_diag.append(r_vel[j] ** 2 / vc)
                    wrap_mask.append(False)
                nis["nis_dvl"] = _own_nis(dvl[k] - h_v, H_v, P[:nd, :nd], r_diag[-2:])
            nu = np.array(z_parts) - np.array(h_parts)
            for i, wrap in enumerate(wrap_mask):
                if wrap:
                    nu[i] = wrap_angle(nu[i])
            H = np.zeros((len(H_rows), n))
            H[:, :nd] = np.array(H_rows)
            x, P, ll = _ekf_update(x, P, nu, H, np.diag(r_diag))
            loglik += ll

        # 2b. Position fix (the mean of fix_count fixes of std fix_std per axis).
        fc = int(fix_count[k])
        if fc > 0:
            H = np.zeros((2, n))
            H[0, 0] = H[1, 1] = 1.0
            nu = fix[k] - x[:2]
            R_fix = np.eye(2) * float(fix_std[k]) ** 2 / fc
            nis["nis_fix"] = _own_nis(nu, H[:, :nd], P[:nd, :nd], np.diag(R_fix))
            x, P, ll = _ekf_update(x, P, nu, H, R_fix)
            loglik += ll

        # 3. Sonar: known association against the map at the start of this phase.
        in_map = set(landmark_ids)
        associated, new = [], []
        claimed = set()
        for m in range(M):
            if not sonar_valid[k, m]:
                continue
            lid = int(sonar_id[k, m])
            if lid < 0:
                continue
            if lid in in_map:
                associated.append(m)
            elif lid not in claimed:
                claimed.add(lid)
                new.append(m)

        # 3a. Joint update with all associated returns.
        if associated:
            na = len(associated)
            H = np.zeros((2 * na, n))
            nu = np.zeros(2 * na)
            R = np.zeros((2 * na, 2 * na))
            for i, m in enumerate(associated):
                j = landmark_ids.index(int(sonar_id[k, m]))
                c0 = nd + 2 * j
                h, Hp, Hm = range_bearing(x[:3], x[c0 : c0 + 2])
                if fej:
                    _, Hp, Hm = range_bearing(prior[:3], first_lm[j])
                H[2 * i : 2 * i + 2, 0:3] = Hp
                H[2 * i : 2 * i + 2, c0 : c0 + 2] = Hm
                nu[2 * i] = float(sonar_range[k, m]) - h[0]
                nu[2 * i + 1] = wrap_angle(float(sonar_bearing[k, m]) - h[1])
                R[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = R_rb
            x, P, ll = _ekf_update(x, P, nu, H, R)
            loglik += ll

        # 3b. Initialize new landmarks one at a time from the updated state.
        for m in new:
            lm, Gx, Gz = init_landmark(x[:3], float(sonar_range[k, m]), float(sonar_bearing[k, m]))
            nn = len(x)
            P_la = Gx @ P[0:3, :]
            P_ll = Gx @ P[0:3, 0:3] @ Gx.T + Gz @ R_rb @ Gz.T
            P_new = np.zeros((nn + 2, nn + 2))
            P_new[:nn, :nn] = P
            P_new[nn:, :nn] = P_la
            P_new[:nn, nn:] = P_la.T
            P_new[nn:, nn:] = P_ll
            P = P_new
            x = np.concatenate([x, lm])
            first_lm.append(np.array(lm, dtype=np.float64))
            landmark_ids.append(int(sonar_id[k, m]))
            n = len(x)

        out.append(
            {
                "x": x.copy(),
                "P": P.copy(),
                "loglik": float(loglik),
                "landmark_ids": list(landmark_ids),
                **nis,
            }
        )
    return out


def _own_nis(nu, H, P, r_diag):
    """nu' (H P H' + diag(r_diag))^-1 nu of one sensor's reading on the belief before it."""
    nu = np.atleast_1d(np.asarray(nu, dtype=np.float64))
    S = H @ P @ H.T + np.diag(np.asarray(r_diag, dtype=np.float64))
    return float(nu @ np.linalg.solve(S, nu))


def wrapped(pose):
    pose = np.array(pose, dtype=np.float64)
    pose[2] = wrap_angle(pose[2])
    return pose


def chi2_quantile(prob, dof):
    """1 dof: the square of a normal quantile; 2 dof: an exponential with mean 2."""
    if prob >= 1.0:
        return np.inf
    if dof == 1:
        return statistics.NormalDist().inv_cdf(0.5 * (1.0 + prob)) ** 2
    return -2.0 * np.log(1.0 - prob)


def _nav_gate(x, P, cc, vc, compass, dvl, r_heading, r_vel, prob, names=()):
    """(compass count, DVL count) after dropping a reading whose NIS is beyond the gate."""
    nd = POSE_DIM + len(names)
    if cc > 0:
        h, H = compass_model(x[:nd], names)
        nu = wrap_angle(float(compass) - h)
        if nu * nu / (H @ P[:nd, :nd] @ H + r_heading**2 / cc) > chi2_quantile(prob, 1):
            cc = 0
    if vc > 0:
        h, H = dvl_model(x[:nd], names)
        nu = np.asarray(dvl, dtype=np.float64) - h
        S = H @ P[:nd, :nd] @ H.T + np.diag(np.asarray(r_vel, dtype=np.float64) ** 2 / vc)
        if nu @ np.linalg.solve(S, nu) > chi2_quantile(prob, 2):
            vc = 0
    return cc, vc


def kalman_filter(x0, P0, F, Q, H, R, zs):
    """Plain linear Kalman filter (predict then update, P = (I - K H) P) over measurements zs.

    Returns (means, covs): lists with the mean and covariance after each update.
    """
    x = np.array(x0, dtype=np.float64).copy()
    P = np.array(P0, dtype=np.float64).copy()
    F = np.asarray(F, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    H = np.asarray(H, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(len(x))
    means, covs = [], []
    for z in zs:
        x = F @ x
        P = F @ P @ F.T + Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (np.asarray(z, dtype=np.float64) - H @ x)
        P = (eye - K @ H) @ P
        means.append(x.copy())
        covs.append(P.copy())
    return means, covs
