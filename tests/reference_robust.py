"""Independent dense numpy float64 reference for the Student-t (robust) sonar update.

Nothing here depends on jax or on the library under test; it is written from the equations
below only, with plain loops and dense matrices.

Gate quantile. For v a ``dim``-dimensional multivariate Student-t with scale S and ``dof``
degrees of freedom, D2 = v' S^-1 v satisfies D2 / dim ~ F(dim, dof), so the gate value x with
P(D2 <= x) = prob is x = dim * F^-1(prob; dim, dof); as dof -> inf, D2 ~ chi2(dim).

Variational-Bayes update of k returns (2 rows each: range, bearing), R = diag(r_range^2,
r_bearing^2) per return, fixed linearization H = [H_1; ...; H_k], nu = [nu_1; ...; nu_k]:

    w_i = 1;  repeat L times:
        Rt = blockdiag(R / w_i),  S = H P H' + Rt,  K = P H' S^-1
        e = nu - H K nu,  C = H (P - K H P) H'
        delta_i = e_i' R^-1 e_i + tr(R^-1 C_ii)
        w_i = (dof + 2) / (dof + delta_i)          (w_i = 1 when dof = inf)
    final: Rt, S, K from the final weights,
        x+ = x + K nu,  P+ = (I - K H) P (I - K H)' + K Rt K'   (Joseph form)

and, with the unweighted S0 = H P H' + blockdiag(R), d = 2k, nis = nu' S0^-1 nu,

    loglik = lgamma((dof + d)/2) - lgamma(dof/2) - (d/2) log(dof pi) - 0.5 log det S0
             - ((dof + d)/2) log(1 + nis/dof)
    loglik = -0.5 (nis + log det S0 + d log(2 pi))        (dof = inf)
"""

import math

import numpy as np
from scipy import stats


def t_gate_quantile(prob, dof, dim):
    """The x with P(v' S^-1 v <= x) = prob for a dim-variate Student-t v (scale S, dof dof).

    x = dim * F^-1(prob; dim, dof), since v' S^-1 v / dim ~ F(dim, dof);
    x = chi2^-1(prob; dim) when dof is inf.
    """
    if math.isinf(dof):
        return float(stats.chi2.ppf(prob, dim))
    return float(dim * stats.f.ppf(prob, dim, dof))


def _blockdiag(blocks):
    size = sum(b.shape[0] for b in blocks)
    out = np.zeros((size, size))
    at = 0
    for b in blocks:
        m = b.shape[0]
        out[at : at + m, at : at + m] = b
        at += m
    return out


def _gain(P, H, Rt):
    """S = H P H' + Rt and K = P H' S^-1 (S symmetric, so K = (S^-1 H P)')."""
    S = H @ P @ H.T + Rt
    S = 0.5 * (S + S.T)
    K = np.linalg.solve(S, H @ P).T
    return S, K


def student_t_update(x, P, H_list, nu_list, r_range, r_bearing, dof, iterations):
    """Variational-Bayes Student-t joint EKF update of k returns (see the module docstring).

    Returns {"x": x+, "P": P+, "weights": w (k,), "nis": nu' S0^-1 nu, "loglik": log p(nu)}.
    """
    x = np.asarray(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    n = x.shape[0]
    k = len(H_list)
    H = np.vstack([np.asarray(h, dtype=np.float64).reshape(2, n) for h in H_list])
    nu = np.concatenate([np.asarray(v, dtype=np.float64).reshape(2) for v in nu_list])
    R = np.diag([float(r_range) ** 2, float(r_bearing) ** 2])
    R_inv = np.diag([1.0 / float(r_range) ** 2, 1.0 / float(r_bearing) ** 2])
    dof = float(dof)
    w = np.ones(k)

    for _ in range(int(iterations)):
        Rt = _blockdiag([R / w[i] for i in range(k)])
        _, K = _gain(P, H, Rt)
        e = nu - H @ (K @ nu)
        C = H @ (P - K @ H @ P) @ H.T
        new_w = np.ones(k)
        for i in range(k):
            e_i = e[2 * i : 2 * i + 2]
            C_ii = C[2 * i : 2 * i + 2, 2 * i : 2 * i + 2]
            delta = float(e_i @ R_inv @ e_i + np.trace(R_inv @ C_ii))
            new_w[i] = 1.0 if math.isinf(dof) else (dof + 2.0) / (dof + delta)
        w = new_w

    Rt = _blockdiag([R / w[i] for i in range(k)])
    _, K = _gain(P, H, Rt)
    x_new = x + K @ nu
    A = np.eye(n) - K @ H
    P_new = A @ P @ A.T + K @ Rt @ K.T
    P_new = 0.5 * (P_new + P_new.T)

    S0 = H @ P @ H.T + _blockdiag([R] * k)
    S0 = 0.5 * (S0 + S0.T)
    nis = float(nu @ np.linalg.solve(S0, nu))
    sign, logdet = np.linalg.slogdet(S0)
    assert sign > 0, "S0 must be positive definite"
    d = 2 * k
    if math.isinf(dof):
        loglik = -0.5 * (nis + logdet + d * math.log(2.0 * math.pi))
    else:
        loglik = (
            math.lgamma(0.5 * (dof + d))
            - math.lgamma(0.5 * dof)
            - 0.5 * d * math.log(dof * math.pi)
            - 0.5 * logdet
            - 0.5 * (dof + d) * math.log1p(nis / dof)
        )
    return {"x": x_new, "P": P_new, "weights": w, "nis": nis, "loglik": float(loglik)}
