"""Independent brute-force numpy float64 reference for data association (paper eqs. 3 and 5).

Everything here is written from the paper and the brief alone, with plain Python loops and
dense matrices, so that it can serve as an oracle for the library's gating, ICNN and JCBB:

* ``chi2_quantile``    chi-square quantile for even degrees of freedom (closed-form CDF,
                       inverted by bisection);
* ``gating_reference`` squared Mahalanobis distance D^2 = nu' S^-1 nu (eq. 5) of every
                       return against every landmark, with the dense 2 x n Jacobian of the
                       range-bearing model (eq. 3) with respect to the FULL state;
* ``icnn_reference``   individual compatibility nearest neighbour, greedy on the global
                       smallest D^2 with mutual exclusion;
* ``jcbb_reference``   joint compatibility by exhaustive enumeration of every hypothesis
                       (no branch and bound: the answer is the definition, not a search);
* ``random_problem``   random small association problems with known ground truth.

State layout: ``mean = [x, y, phi, vx, vy, m1x, m1y, m2x, m2y, ...]`` (length n = 5 + 2N),
``cov`` (n x n), ``active`` (N,) bool marks the landmark slots that exist.  Return i is
``z[i] = [range, bearing]``, ``valid[i]`` says whether it is a real return.  The measurement
noise is R = diag(r_range^2, r_bearing^2) for every return (scalars, or one value per return).

Nothing here depends on jax or on the library under test; only numpy, math and itertools
(plus ``wrap_angle`` / ``range_bearing`` from the existing dense EKF reference).
"""

import itertools
import math

import numpy as np

from tests.reference_ekf import range_bearing, wrap_angle

POSE_DIM = 5  # x, y, phi, vx, vy


# --------------------------------------------------------------------------------------------
# chi-square quantile (even degrees of freedom)
# --------------------------------------------------------------------------------------------


def chi2_sf_even(x, dof):
    """Survival function of chi-square with even ``dof`` = 2k:
    exp(-x/2) * sum_{j<k} (x/2)^j / j!  (so the CDF is 1 minus this)."""
    if dof < 2 or dof % 2:
        raise ValueError(f"dof must be a positive even integer, got {dof}")
    if x <= 0.0:
        return 1.0
    k = dof // 2
    half = 0.5 * x
    term, total = 1.0, 0.0
    for j in range(k):
        total += term
        term *= half / (j + 1)
    return math.exp(-half) * total


def chi2_quantile(prob, dof):
    """Quantile x with P(chi2_dof <= x) = prob, for even dof = 2k (k >= 1).

    Solves sf(x) = 1 - prob (the survival form avoids cancellation for prob near 1) by
    bisection on a bracket found by doubling, to ~1e-12 relative precision.
    For dof = 2 the result equals -2 log(1 - prob).
    """
    prob = float(prob)
    if not 0.0 < prob < 1.0:
        raise ValueError(f"prob must lie in (0, 1), got {prob}")
    tail = 1.0 - prob
    lo, hi = 0.0, 1.0
    while chi2_sf_even(hi, dof) > tail:  # sf is decreasing: grow hi until sf(hi) <= tail
        lo, hi = hi, 2.0 * hi
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if chi2_sf_even(mid, dof) > tail:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------------
# measurement model pieces
# --------------------------------------------------------------------------------------------


def _noise_cov(r_range, r_bearing, m):
    """Per-return 2x2 noise covariances R_i = diag(r_range_i^2, r_bearing_i^2), shape (m,2,2)."""
    rr = np.broadcast_to(np.asarray(r_range, dtype=np.float64), (m,))
    rb = np.broadcast_to(np.asarray(r_bearing, dtype=np.float64), (m,))
    R = np.zeros((m, 2, 2))
    R[:, 0, 0] = rr**2
    R[:, 1, 1] = rb**2
    return R


def pair_innovation_jacobian(mean, z_i, j):
    """Innovation nu (2,) of return ``z_i`` against landmark slot ``j`` and the dense 2 x n
    Jacobian H of the predicted measurement with respect to the full state (eq. 3).

    nu = [z_range - range, wrap(z_bearing - bearing)]; H is zero outside the pose columns
    (x, y, phi) and the two columns of landmark j.
    """
    mean = np.asarray(mean, dtype=np.float64)
    n = mean.shape[0]
    c = POSE_DIM + 2 * j
    h, Hp, Hm = range_bearing(mean[:3], mean[c : c + 2])
    nu = np.array([float(z_i[0]) - h[0], float(wrap_angle(float(z_i[1]) - h[1]))])
    H = np.zeros((2, n))
    H[:, 0:3] = Hp
    H[:, c : c + 2] = Hm
    return nu, H


def _check_shapes(mean, cov, active, z, valid):
    mean = np.asarray(mean, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    active = np.asarray(active, dtype=bool)
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    valid = np.asarray(valid, dtype=bool)
    n = mean.shape[0]
    n_lm = active.shape[0]
    if n != POSE_DIM + 2 * n_lm or cov.shape != (n, n):
        raise ValueError(f"inconsistent shapes: mean {mean.shape}, cov {cov.shape}, N={n_lm}")
    if valid.shape != (z.shape[0],):
        raise ValueError(f"valid shape {valid.shape} does not match z {z.shape}")
    return mean, cov, active, z, valid


# --------------------------------------------------------------------------------------------
# gating (individual compatibility)
# --------------------------------------------------------------------------------------------


def gating_reference(mean, cov, active, z, valid, r_range, r_bearing):
    """Squared Mahalanobis distances d2 (M, N): d2[i, j] = nu' S^-1 nu (eq. 5) with
    S = H P H' + R, H the dense 2 x n Jacobian w.r.t. the full state.  +inf where landmark j is
    inactive or return i is invalid."""
    mean, cov, active, z, valid = _check_shapes(mean, cov, active, z, valid)
    m, n_lm = z.shape[0], active.shape[0]
    R = _noise_cov(r_range, r_bearing, m)
    d2 = np.full((m, n_lm), np.inf)
    for i in range(m):
        if not valid[i]:
            continue
        for j in range(n_lm):
            if not active[j]:
                continue
            nu, H = pair_innovation_jacobian(mean, z[i], j)
            S = H @ cov @ H.T + R[i]
            d2[i, j] = float(nu @ np.linalg.solve(S, nu))
    return d2


def compatible_options(d2, gate_prob):
    """Per return, the sorted list of individually compatible landmark slots
    (d2[i, j] < chi2_quantile(gate_prob, 2))."""
    gate = chi2_quantile(gate_prob, 2)
    return [[int(j) for j in np.flatnonzero(row < gate)] for row in d2]


# --------------------------------------------------------------------------------------------
# ICNN
# --------------------------------------------------------------------------------------------


def icnn_reference(mean, cov, active, z, valid, r_range, r_bearing, gate_prob):
    """Individual compatibility nearest neighbour with mutual exclusion.

    Repeatedly takes the individually compatible pair (i, j) with the globally smallest d2 among
    returns and landmarks not yet taken (exact ties: smaller i, then smaller j).
    Returns slots (M,) int, -1 = unpaired.
    """
    d2 = gating_reference(mean, cov, active, z, valid, r_range, r_bearing)
    options = compatible_options(d2, gate_prob)
    m = d2.shape[0]
    slots = np.full(m, -1, dtype=int)
    taken_lm = set()
    while True:
        best = None
        for i in range(m):
            if slots[i] >= 0:
                continue
            for j in options[i]:
                if j in taken_lm:
                    continue
                if best is None or d2[i, j] < best[0]:
                    best = (d2[i, j], i, j)
        if best is None:
            return slots
        _, i, j = best
        slots[i] = j
        taken_lm.add(j)


# --------------------------------------------------------------------------------------------
# JCBB (exhaustive)
# --------------------------------------------------------------------------------------------


def enumerate_hypotheses(options, valid):
    """All hypotheses: each valid return gets one of its compatible slots or -1 (none), each
    invalid return gets -1, and no landmark is used twice.  Yields tuples of length M."""
    per_return = [
        ([-1] + list(opts)) if ok else [-1] for opts, ok in zip(options, valid, strict=True)
    ]
    for hyp in itertools.product(*per_return):
        used = [j for j in hyp if j >= 0]
        if len(used) == len(set(used)):
            yield hyp


def joint_d2(mean, cov, z, R, hyp, cache=None):
    """Joint squared Mahalanobis distance nu_H' S_H^-1 nu_H of hypothesis ``hyp`` (slot per
    return, -1 = none): nu_H stacks the k paired innovations, H (2k x n) stacks their dense
    Jacobians (pose columns shared), S_H = H P H' + blockdiag(R_i).  0.0 for k = 0.
    ``cache`` (optional dict) memoises ``pair_innovation_jacobian`` per (i, j)."""
    pairs = [(i, j) for i, j in enumerate(hyp) if j >= 0]
    k = len(pairs)
    if k == 0:
        return 0.0
    n = mean.shape[0]
    nu = np.zeros(2 * k)
    H = np.zeros((2 * k, n))
    Rb = np.zeros((2 * k, 2 * k))
    for a, (i, j) in enumerate(pairs):
        if cache is None:
            nu_a, H_a = pair_innovation_jacobian(mean, z[i], j)
        else:
            if (i, j) not in cache:
                cache[i, j] = pair_innovation_jacobian(mean, z[i], j)
            nu_a, H_a = cache[i, j]
        nu[2 * a : 2 * a + 2] = nu_a
        H[2 * a : 2 * a + 2] = H_a
        Rb[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = R[i]
    S = H @ cov @ H.T + Rb
    L = np.linalg.cholesky(S)
    y = np.linalg.solve(L, nu)
    return float(y @ y)


def jcbb_reference(mean, cov, active, z, valid, r_range, r_bearing, gate_prob):
    """Joint compatibility by brute force.

    Enumerates every hypothesis (``enumerate_hypotheses``) built from individually compatible
    pairs; a hypothesis with k >= 1 pairings is jointly compatible when its joint d2 is below
    chi2_quantile(gate_prob, 2k); the empty hypothesis is compatible with joint d2 = 0.
    Returns the compatible hypothesis with the most pairings, ties broken by the smallest joint
    d2 (exact ties: first in enumeration order), as (slots (M,) int with -1 = unpaired, d2).
    """
    mean, cov, active, z, valid = _check_shapes(mean, cov, active, z, valid)
    m = z.shape[0]
    R = _noise_cov(r_range, r_bearing, m)
    d2 = gating_reference(mean, cov, active, z, valid, r_range, r_bearing)
    options = compatible_options(d2, gate_prob)
    gates, cache = {}, {}
    best_hyp, best_k, best_d2 = (-1,) * m, 0, 0.0
    for hyp in enumerate_hypotheses(options, valid):
        k = sum(1 for j in hyp if j >= 0)
        if k == 0:
            continue  # the empty hypothesis is the initial best
        jd2 = joint_d2(mean, cov, z, R, hyp, cache)
        if k not in gates:
            gates[k] = chi2_quantile(gate_prob, 2 * k)
        if jd2 >= gates[k]:
            continue
        if k > best_k or (k == best_k and jd2 < best_d2):
            best_hyp, best_k, best_d2 = hyp, k, jd2
    return np.array(best_hyp, dtype=int), float(best_d2)


# --------------------------------------------------------------------------------------------
# random problems
# --------------------------------------------------------------------------------------------


def random_problem(rng, m, n_landmarks, clutter=0.0, ambiguous=False):
    """A random small association problem with known truth.

    * pose near the origin (|x|, |y| <= 2 m), random heading, small velocity;
    * landmarks 5-40 m from the vehicle, each slot active with probability 0.8 (at least one);
      inactive slots have zero mean and an uncorrelated unit covariance block;
    * cov = D C D with C the correlation matrix of A A' + I (A of rank 3, so pose and landmarks
      are correlated), D the stds: pose 0.1-1 m, 0.01-0.05 rad, velocity 0.05-0.5 m/s,
      landmarks 0.2-2 m;
    * ``ambiguous``: about half of the active landmarks get a partner slot moved to within
      0.5-2 of their position std, so several slots are compatible with one return;
    * the true state is a draw from N(mean, cov); each return is clutter with probability
      ``clutter`` (a random point 1-40 m from the true vehicle, truth -1), otherwise it hits a
      distinct random active landmark (truth = slot) with noise r_range 0.3-1 m,
      r_bearing 0.5-2 deg (excess returns beyond the number of active slots become clutter);
    * each return is invalid with probability 0.15 (truth -1 then, z still finite).

    Returns dict(mean, cov, active, z, valid, r_range, r_bearing, truth).
    """
    n_lm = int(n_landmarks)
    n = POSE_DIM + 2 * n_lm
    active = rng.random(n_lm) < 0.8
    if n_lm > 0 and not active.any():
        active[rng.integers(n_lm)] = True
    act = np.flatnonzero(active)

    # standard deviations
    std = np.ones(n)
    std[0:2] = rng.uniform(0.1, 1.0, 2)
    std[2] = rng.uniform(0.01, 0.05)
    std[3:5] = rng.uniform(0.05, 0.5, 2)
    lm_std = rng.uniform(0.2, 2.0, n_lm)
    for j in range(n_lm):
        std[POSE_DIM + 2 * j : POSE_DIM + 2 * j + 2] = lm_std[j] * rng.uniform(0.8, 1.2, 2)

    # mean
    mean = np.zeros(n)
    mean[0:2] = rng.uniform(-2.0, 2.0, 2)
    mean[2] = rng.uniform(-np.pi, np.pi)
    mean[3:5] = rng.uniform(-1.0, 1.0, 2)
    for j in act:
        rho, ang = rng.uniform(5.0, 40.0), rng.uniform(-np.pi, np.pi)
        mean[POSE_DIM + 2 * j] = mean[0] + rho * np.cos(ang)
        mean[POSE_DIM + 2 * j + 1] = mean[1] + rho * np.sin(ang)
    if ambiguous and len(act) >= 2:
        order = rng.permutation(act)
        for a in range(0, len(order) - 1, 2):
            if rng.random() < 0.5 and a > 0:
                continue  # keep the first pair always, about half of the others
            j1, j2 = int(order[a]), int(order[a + 1])
            c1, c2 = POSE_DIM + 2 * j1, POSE_DIM + 2 * j2
            sig = max(lm_std[j1], lm_std[j2])
            ang = rng.uniform(-np.pi, np.pi)
            off = rng.uniform(0.5, 2.0) * sig * np.array([np.cos(ang), np.sin(ang)])
            mean[c2 : c2 + 2] = mean[c1 : c1 + 2] + off
            if np.hypot(*(mean[c2 : c2 + 2] - mean[0:2])) < 3.0:  # keep clear of the vehicle
                mean[c2 : c2 + 2] = mean[c1 : c1 + 2] - off

    # covariance: correlated over the pose and active landmarks, identity on inactive slots
    A = rng.normal(size=(n, 3))
    C = A @ A.T + np.eye(n)
    d = np.sqrt(np.diag(C))
    C = C / np.outer(d, d)
    for j in range(n_lm):
        if not active[j]:
            c = POSE_DIM + 2 * j
            C[c : c + 2, :] = 0.0
            C[:, c : c + 2] = 0.0
            C[c : c + 2, c : c + 2] = np.eye(2)
    cov = C * np.outer(std, std)
    cov = 0.5 * (cov + cov.T)

    # true state and returns
    true_state = mean + np.linalg.cholesky(cov) @ rng.normal(size=n)
    r_range = float(rng.uniform(0.3, 1.0))
    r_bearing = float(np.deg2rad(rng.uniform(0.5, 2.0)))
    is_clutter = rng.random(m) < clutter
    hits = rng.permutation(act)
    truth = np.full(m, -1, dtype=int)
    z = np.zeros((m, 2))
    h_next = 0
    for i in range(m):
        if not is_clutter[i] and h_next < len(hits):
            j = int(hits[h_next])
            h_next += 1
            c = POSE_DIM + 2 * j
            target = true_state[c : c + 2]
            truth[i] = j
        else:
            rho, ang = rng.uniform(1.0, 40.0), rng.uniform(-np.pi, np.pi)
            target = true_state[0:2] + rho * np.array([np.cos(ang), np.sin(ang)])
        h, _, _ = range_bearing(true_state[0:3], target)
        z[i, 0] = h[0] + r_range * rng.normal()
        z[i, 1] = float(wrap_angle(h[1] + r_bearing * rng.normal()))
    valid = rng.random(m) >= 0.15
    truth[~valid] = -1
    return dict(
        mean=mean,
        cov=cov,
        active=active,
        z=z,
        valid=valid,
        r_range=r_range,
        r_bearing=r_bearing,
        truth=truth,
    )


# --------------------------------------------------------------------------------------------
# self-check
# --------------------------------------------------------------------------------------------


def _self_check(n_problems=200, gate_prob=0.99, seed=0):
    import time

    for k in range(1, 7):  # closed form for dof 2, monotone in dof, CDF round trip
        q = chi2_quantile(gate_prob, 2 * k)
        assert abs(chi2_sf_even(q, 2 * k) - (1.0 - gate_prob)) < 1e-12
    q2 = chi2_quantile(gate_prob, 2)
    assert abs(q2 - (-2.0 * math.log(1.0 - gate_prob))) <= 1e-11 * q2

    rng = np.random.default_rng(seed)
    n_hyp, n_differ, n_jc_ok, n_ic_ok, n_returns = 0, 0, 0, 0, 0
    t0 = time.perf_counter()
    for p in range(n_problems):
        m = int(rng.integers(1, 7))
        n_lm = int(rng.integers(1, 11))
        prob = random_problem(rng, m, n_lm, clutter=0.2 * (p % 3 == 1), ambiguous=p % 2 == 0)
        args = [prob[key] for key in ("mean", "cov", "active", "z", "valid")]
        noise = (prob["r_range"], prob["r_bearing"])
        d2 = gating_reference(*args, *noise)
        n_hyp += sum(
            1 for _ in enumerate_hypotheses(compatible_options(d2, gate_prob), prob["valid"])
        )
        ic = icnn_reference(*args, *noise, gate_prob)
        jc, jd2 = jcbb_reference(*args, *noise, gate_prob)
        if (jc >= 0).sum() == 1:  # a single pairing: joint d2 is the individual d2
            i = int(np.flatnonzero(jc >= 0)[0])
            assert abs(jd2 - d2[i, jc[i]]) <= 1e-9 * max(1.0, jd2)
        n_differ += bool(np.any(ic != jc))
        n_jc_ok += int((jc == prob["truth"]).sum())
        n_ic_ok += int((ic == prob["truth"]).sum())
        n_returns += m
    dt = time.perf_counter() - t0
    print(f"{n_problems} problems in {dt:.2f} s")
    print(f"mean hypotheses enumerated per problem: {n_hyp / n_problems:.1f}")
    print(f"JCBB and ICNN differ on {n_differ} / {n_problems} problems")
    print(f"returns matching truth: JCBB {n_jc_ok}/{n_returns}, ICNN {n_ic_ok}/{n_returns}")


if __name__ == "__main__":
    _self_check()
