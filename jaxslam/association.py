"""Data association for sonar returns: vectorized Mahalanobis gating (eq. 5) and pairing.

Everything here is one batched computation over the m returns of a step and all N landmark
slots; no Python loop, no per-pair dispatch. The filter calls :func:`associate` only, so new
methods (ICNN, JCBB) slot in behind the same boundary.

Methods (a pair (return i, landmark j) is *individually compatible* when its squared
Mahalanobis distance D^2 (eq. 5) is below ``chi2_2(gate_prob)``):
- ``"nn"``: gated nearest neighbour, each return on its own (two returns may take the same
  landmark).
- ``"icnn"``: individual compatibility nearest neighbour with mutual exclusion: the globally
  closest compatible pair is fixed first, its return and landmark are removed, and so on.
- ``"jcbb"``: joint compatibility branch and bound (Neira & Tardos 2001): among all pairings of
  individually compatible pairs with no landmark used twice, the one with the most pairings
  whose *joint* innovation passes the chi-square test with 2k degrees of freedom, ties broken by
  the lowest joint D^2. The search is an explicit depth-first ``lax.while_loop`` over the
  returns (pairings in increasing D^2 first, then "unpaired"), pruned by the bound "pairings so
  far + returns left that have a candidate" and by joint D^2: D^2 only grows as pairings are
  added, so a node whose D^2 already exceeds ``chi2_{2 * bound}`` cannot lead to a compatible
  hypothesis. That prune is exact (unlike pruning on the node's own test), so the result is
  the exact optimum over the candidates. Work per step is bounded by ``max_nodes`` loop
  iterations (one hypothesis evaluated each, a 2m x 2m Cholesky); when the bound is hit the
  best hypothesis found so far is returned and ``truncated`` is set. Each return considers its
  ``max_candidates`` nearest compatible landmarks (more is reported as ``truncated`` too).
- ``"known"``: the true ``landmark_id`` of each return picks the landmark (simulation, scoring,
  and the reference tests). Clutter (id -1) is rejected.

For every method, a return left unpaired starts a new landmark when it lies beyond
``chi2_2(new_landmark_prob)`` of every landmark; in between the two gates it is ambiguous and
rejected (so clutter near the map does not spawn duplicates). With ``Returns.exclusive`` (each
landmark gives at most one return a step) the landmarks taken by other returns of the step do
not count for that test. With Student-t returns (``gate(..., dof=)``) every gate is the t's
quantile instead of the chi-square's (:func:`gate_quantile`, :func:`t_even_quantiles`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxslam import models, small_linalg
from jaxslam.contracts import ASSOCIATION_METHODS as METHODS
from jaxslam.contracts import Assoc

MAX_CANDIDATES = 8  # nearest compatible landmarks a return considers in JCBB


class Gating(NamedTuple):
    """Innovations of every return against every landmark slot, and their statistics."""

    predicted: Float[Array, "N 2"]
    h_pose: Float[Array, "N 2 3"]
    h_landmark: Float[Array, "N 2 2"]
    innovation: Float[Array, "M N 2"]
    innovation_cov: Float[Array, "N 2 2"]
    d2: Float[Array, "M N"]  # squared Mahalanobis distance, +inf for inactive slots
    # Student-t returns' degrees of freedom (the gates are then the t's quantiles); None: the
    # Gaussian (chi-square gates)
    dof: Float[Array, ""] | None = None


class Association(NamedTuple):
    """The association of one step's returns (one entry per return slot)."""

    slot: Int[Array, " M"]  # landmark slot fused with (FUSED), else -1
    kind: Int[Array, " M"]  # an :class:`Assoc` code
    d2: Float[Array, " M"]  # squared Mahalanobis distance to the chosen / nearest landmark
    nodes: Int[Array, ""]  # JCBB hypotheses evaluated this step (0 for other methods)
    truncated: Bool[Array, ""]  # JCBB hit max_nodes or max_candidates this step


def chi2_2dof(prob: ArrayLike) -> Array:
    """Chi-square quantile for 2 degrees of freedom (closed form, differentiable)."""
    return -2.0 * jnp.log1p(-prob)


def gate_quantile(prob: ArrayLike, dof: ArrayLike | None = None) -> Array:
    """The gate on a return's D^2 at probability ``prob``: the chi-square quantile for 2
    degrees of freedom, or with ``dof`` (Student-t returns, traced; inf is the Gaussian) the
    quantile of D^2 = v' S^-1 v of a bivariate t of scale S, D^2 / 2 ~ F(2, dof), whose CDF
    ``1 - (1 + x / dof)^(-dof / 2)`` inverts in closed form: ``dof ((1 - prob)^(-2 / dof) -
    1)``. Differentiable in both."""
    chi = chi2_2dof(prob)
    if dof is None:
        return chi
    dof = jnp.asarray(dof)
    finite = jnp.isfinite(dof)
    d = jnp.where(finite, dof, 1.0)  # the unused branch stays finite (its gradient too)
    return jnp.where(finite, d * jnp.expm1(-(2.0 / d) * jnp.log1p(-prob)), chi)


def t_even_quantiles(prob: Float[ArrayLike, ""], dof: Float[ArrayLike, ""], k_max: int) -> Array:
    """The joint gates of Student-t returns: quantiles at ``prob`` of D^2 of a 2k-dimensional
    multivariate t with ``dof`` degrees of freedom (``D^2 / 2k ~ F(2k, dof)``) for k = 0, 1,
    ..., k_max (entry 0 is 0); the chi-square ones (:func:`chi2_even_quantiles`) where ``dof``
    is inf. The CDF is the regularized incomplete beta ``I_u(k, dof / 2)`` at ``u = x / (x +
    dof)``, inverted by a fixed number of bisections in u (a comparison threshold: no
    gradient)."""
    prob = jax.lax.stop_gradient(jnp.asarray(prob))
    dof = jax.lax.stop_gradient(jnp.asarray(dof, prob.dtype))
    finite = jnp.isfinite(dof)
    d = jnp.where(finite, dof, 1.0)
    k = jnp.arange(1, k_max + 1, dtype=prob.dtype)
    lo = jnp.zeros_like(k)
    hi = jnp.ones_like(k)
    for _ in range(60 if prob.dtype == jnp.float64 else 30):  # static bisection steps
        mid = 0.5 * (lo + hi)
        below = jax.scipy.special.betainc(k, 0.5 * d, mid) < prob
        lo, hi = jnp.where(below, mid, lo), jnp.where(below, hi, mid)
    u = 0.5 * (lo + hi)
    t = d * u / (1.0 - u)
    chi = chi2_even_quantiles(prob, k_max)
    return jnp.where(finite, jnp.concatenate([jnp.zeros(1, prob.dtype), t]), chi)


def chi2_even_quantiles(prob: Float[ArrayLike, ""], k_max: int) -> Float[Array, " K"]:
    """Chi-square quantiles at ``prob`` for 0, 2, 4, ..., 2 k_max degrees of freedom.

    Even degrees of freedom have the closed-form CDF ``1 - exp(-x/2) sum_{j<k} (x/2)^j / j!``
    and density ``exp(-x/2) (x/2)^(k-1) / (2 (k-1)!)``: Newton's method from the
    Wilson-Hilferty guess converges in a few unrolled steps (traced ``prob``, so gate sweeps
    do not recompile; cheap enough to run every step). Entry 0 is 0.
    """
    prob = jnp.asarray(prob)
    dtype = prob.dtype
    k = jnp.arange(1, k_max + 1, dtype=dtype)
    j = jnp.arange(k_max, dtype=dtype)
    log_fact = jnp.cumsum(jnp.log(jnp.maximum(j, 1.0)))  # log j!
    dof = 2.0 * k
    z = jnp.sqrt(2.0) * jax.scipy.special.erfinv(2.0 * prob - 1.0)
    c = 2.0 / (9.0 * dof)
    x = dof * jnp.maximum(1.0 - c + z * jnp.sqrt(c), 0.1) ** 3
    for _ in range(8):  # static: a fixed number of vectorized Newton steps
        h = 0.5 * x
        log_h = jnp.log(h)
        terms = jnp.exp(j[None, :] * log_h[:, None] - h[:, None] - log_fact[None, :])
        sf = jnp.sum(jnp.where(j[None, :] < k[:, None], terms, 0.0), axis=1)
        pdf = 0.5 * jnp.exp((k - 1.0) * log_h - h - log_fact[(k - 1).astype(jnp.int32)])
        x = jnp.maximum(x - ((1.0 - sf) - prob) / pdf, 0.25 * x)
    return jnp.concatenate([jnp.zeros(1, dtype), x])


def landmark_offset(n: int, n_max: int) -> int:
    """The index of the first landmark coordinate in a state of ``n`` entries with ``n_max``
    landmark slots: the navigation block's size (the pose, then any bias states)."""
    offset = n - 2 * n_max
    if offset < models.POSE_DIM:
        raise ValueError(f"a state of {n} entries cannot hold a pose and {n_max} landmarks")
    return offset


def landmark_blocks(cov: Float[ArrayLike, "n n"], n_max: int):
    """Pose-landmark cross blocks (N, 3, 2) and landmark diagonal blocks (N, 2, 2) of ``cov``
    (the landmarks after the navigation block, see :func:`landmark_offset`)."""
    offset = landmark_offset(jnp.shape(cov)[-1], n_max)
    p_pl = cov[0:3, offset:].reshape(3, n_max, 2).transpose(1, 0, 2)
    idx = offset + 2 * jnp.arange(n_max)[:, None] + jnp.arange(2)[None, :]
    p_ll = cov[idx[:, :, None], idx[:, None, :]]
    return p_pl, p_ll


def gate(
    mean: Float[ArrayLike, " n"],
    cov: Float[ArrayLike, "n n"],
    active: Bool[ArrayLike, " N"],
    z: Float[ArrayLike, "M 2"],
    r_range: Float[ArrayLike, ""],
    r_bearing: Float[ArrayLike, ""],
    linearize_at: tuple[Float[ArrayLike, " 3"], Float[ArrayLike, "N 2"]] | None = None,
    dof: Float[ArrayLike, ""] | None = None,
) -> Gating:
    """Innovations, covariances S and D^2 = v' S^-1 v (eq. 5) of all return-landmark pairs.

    ``dof``: the degrees of freedom of Student-t returns (``r_range`` and ``r_bearing`` their
    scale), kept in the result for :func:`associate`'s gates; None: Gaussian returns.

    The Jacobians are evaluated at the current estimate, or at ``linearize_at = (pose,
    landmarks)`` (first-estimates Jacobians); the predicted returns always at the estimate.
    """
    n_max = active.shape[0]
    pose3 = mean[0:3]
    landmarks = mean[landmark_offset(jnp.shape(mean)[-1], n_max) :].reshape(n_max, 2)
    predicted = jax.vmap(models.sonar, (None, 0))(pose3, landmarks)
    jac_pose, jac_lm = (pose3, landmarks) if linearize_at is None else linearize_at
    h_pose, h_lm = jax.vmap(models.sonar_jacobians, (None, 0))(jac_pose, jac_lm)
    p_pl, p_ll = landmark_blocks(cov, n_max)
    p_pp = cov[0:3, 0:3]
    cross = jnp.einsum("nip,npl,njl->nij", h_pose, p_pl, h_lm)
    s = (
        jnp.einsum("nip,pq,njq->nij", h_pose, p_pp, h_pose)
        + cross
        + jnp.swapaxes(cross, 1, 2)
        + jnp.einsum("nik,nkl,njl->nij", h_lm, p_ll, h_lm)
        + jnp.diag(jnp.stack([r_range**2, r_bearing**2]))[None, :, :]
    )
    s = 0.5 * (s + jnp.swapaxes(s, 1, 2))
    innovation = models.sonar_residual(z[:, None, :], predicted[None, :, :])
    a, b, c = s[:, 0, 0], s[:, 0, 1], s[:, 1, 1]
    det = a * c - b * b
    v0, v1 = innovation[..., 0], innovation[..., 1]
    d2 = (c[None, :] * v0 * v0 - 2.0 * b[None, :] * v0 * v1 + a[None, :] * v1 * v1) / det[None, :]
    d2 = jnp.where(active[None, :], d2, jnp.inf)
    return Gating(predicted, h_pose, h_lm, innovation, s, d2, dof)


def _finish(
    gating: Gating, usable, slot, new_landmark_prob, dof, exclusive=False
) -> tuple[Array, Array, Array]:
    """(slot, kind, d2) of returns paired in ``slot`` (or -1): unpaired returns beyond the
    second gate of every landmark start one, the rest are ambiguous and rejected. With
    ``exclusive`` (each landmark gives at most one return a step) the landmarks paired with
    other returns of the step are not counted: a return left over beside them is another
    landmark."""
    m, n = gating.d2.shape
    dmin = jnp.min(gating.d2, axis=1)
    fuse = usable & (slot >= 0)
    if exclusive:
        taken = jnp.zeros(n, bool).at[jnp.where(fuse, slot, n)].set(True, mode="drop")
        d_new = jnp.min(jnp.where(taken[None, :], jnp.inf, gating.d2), axis=1)
    else:
        d_new = dmin
    new = usable & ~fuse & (d_new > gate_quantile(new_landmark_prob, dof))
    kind = jnp.where(fuse, Assoc.FUSED, jnp.where(new, Assoc.NEW, Assoc.REJECTED))
    chosen = gating.d2[jnp.arange(m), jnp.clip(slot, 0, gating.d2.shape[1] - 1)]
    return jnp.where(fuse, slot, -1), kind, jnp.where(fuse, chosen, dmin)


def _compatible(gating: Gating, usable, gate_prob, dof) -> Array:
    return usable[:, None] & (gating.d2 < gate_quantile(gate_prob, dof))


def _nearest_neighbour(gating: Gating, usable, gate_prob, dof):
    best = jnp.argmin(gating.d2, axis=1)
    fuse = jnp.any(_compatible(gating, usable, gate_prob, dof), axis=1)
    return jnp.where(fuse, best, -1)


def _icnn(gating: Gating, usable, gate_prob, dof):
    """Greedy global nearest neighbour with mutual exclusion (m passes over the M x N gate)."""
    m, n = gating.d2.shape
    d2 = jnp.where(_compatible(gating, usable, gate_prob, dof), gating.d2, jnp.inf)

    def take(_, carry):
        d2, slot = carry
        flat = jnp.argmin(d2)
        i, j = flat // n, (flat % n).astype(jnp.int32)
        ok = jnp.isfinite(d2[i, j])
        slot = slot.at[i].set(jnp.where(ok, j, slot[i]))
        d2 = jnp.where(ok, d2.at[i, :].set(jnp.inf).at[:, j].set(jnp.inf), d2)
        return d2, slot

    _, slot = jax.lax.fori_loop(0, m, take, (d2, jnp.full(m, -1, jnp.int32)))
    return slot


class _Search(NamedTuple):
    depth: Int[Array, ""]  # the return whose option is tried next; -1 = search finished
    option: Int[Array, " M"]  # option index per return: candidate < n_cand, n_cand = unpaired
    hyp: Int[Array, " M"]  # current partial hypothesis: candidate index per return, -1 unpaired
    best: Int[Array, " M"]
    best_count: Int[Array, ""]
    best_d2: Float[Array, ""]
    nodes: Int[Array, ""]


def _jcbb(
    gating: Gating, cov, usable, gate_prob, r_range, r_bearing, max_nodes, max_candidates, dof
):
    """JCBB; a step where at most one return has a compatible landmark needs no search (the
    joint test is then the individual one), and ``lax.cond`` skips the search's setup too
    (under ``vmap`` both branches run; under ``lax.map`` and for one mission only one)."""
    compat = _compatible(gating, usable, gate_prob, dof)
    trivial = jnp.sum(jnp.any(compat, axis=1)) <= 1

    def nearest(_):
        best = jnp.argmin(jnp.where(compat, gating.d2, jnp.inf), axis=1).astype(jnp.int32)
        slot = jnp.where(jnp.any(compat, axis=1), best, -1)
        return slot, jnp.zeros((), jnp.int32), jnp.zeros((), bool)

    def search(_):
        return _jcbb_search(
            gating, cov, compat, gate_prob, r_range, r_bearing, max_nodes, max_candidates, dof
        )

    return jax.lax.cond(trivial, nearest, search, None)


def _jcbb_search(
    gating, cov, compat, gate_prob, r_range, r_bearing, max_nodes, max_candidates, dof
):
    m, n_max = gating.d2.shape
    k = min(max_candidates, n_max)
    dtype = gating.d2.dtype
    neg, cand = jax.lax.top_k(jnp.where(compat, -gating.d2, -jnp.inf), k)  # nearest first
    n_cand = jnp.sum(jnp.isfinite(neg), axis=1).astype(jnp.int32)
    cand_truncated = jnp.any(jnp.sum(compat, axis=1) > k)
    # Returns after level d that still have a candidate: the bound's optimistic remainder.
    has = (n_cand > 0).astype(jnp.int32)
    remaining = jnp.sum(has) - jnp.cumsum(has)
    if dof is None:
        thresholds = chi2_even_quantiles(gate_prob, m)
    else:
        thresholds = t_even_quantiles(gate_prob, dof, m)

    # Innovation covariances between all candidate pairs, once per step: (C, 2, C, 2), C = m k,
    # S_ab = H_a P H_b' with H = [H_pose | H_landmark] touching 3 pose and 2 landmark columns.
    c = m * k
    flat = cand.reshape(c)
    offset = landmark_offset(jnp.shape(cov)[-1], n_max)
    lm_cols = (offset + 2 * flat[:, None] + jnp.arange(2)[None, :]).reshape(2 * c)
    hp, hl = gating.h_pose[flat], gating.h_landmark[flat]  # (C, 2, 3), (C, 2, 2)
    p_pp = cov[0:3, 0:3]
    p_pl = cov[0:3, lm_cols].reshape(3, c, 2)
    p_ll = cov[lm_cols[:, None], lm_cols[None, :]].reshape(c, 2, c, 2)
    cross = jnp.einsum("aip,pbj->aibj", hp, jnp.einsum("pbl,bjl->pbj", p_pl, hl))
    s_all = (
        jnp.einsum("aiq,bjq->aibj", jnp.einsum("aip,pq->aiq", hp, p_pp), hp)
        + cross
        + jnp.transpose(cross, (2, 3, 0, 1))
        + jnp.einsum("aibl,bjl->aibj", jnp.einsum("aik,akbl->aibl", hl, p_ll), hl)
    )
    nu_all = gating.innovation[jnp.repeat(jnp.arange(m), k), flat]  # (C, 2)
    r_block = jnp.diag(jnp.stack([r_range**2, r_bearing**2]))
    eye_m = jnp.eye(m, dtype=dtype)

    def joint_d2(hyp):
        sel = hyp >= 0
        idx = jnp.arange(m) * k + jnp.maximum(hyp, 0)
        s_h = s_all[idx][:, :, idx] + eye_m[:, None, :, None] * r_block[None, :, None, :]
        both = (sel[:, None] & sel[None, :])[:, None, :, None]
        s_h = jnp.where(both, s_h, eye_m[:, None, :, None] * jnp.eye(2, dtype=dtype)[None, :, None])
        s_h = s_h.reshape(2 * m, 2 * m)
        nu = jnp.where(sel[:, None], nu_all[idx], 0.0).reshape(2 * m)
        chol = small_linalg.cholesky(0.5 * (s_h + s_h.T))
        w = small_linalg.forward_substitution(chol, nu[:, None])[:, 0]
        d2 = jnp.sum(w * w)
        return jnp.where(jnp.isfinite(d2), d2, jnp.inf)

    lm_of = cand  # (M, K) landmark of each candidate
    levels = jnp.arange(m)

    def body(st: _Search) -> _Search:
        d = st.depth
        o = st.option[d]
        exhausted = o > n_cand[d]
        unpaired = o == n_cand[d]
        kk = jnp.clip(o, 0, k - 1)
        taken = (
            (levels < d) & (st.hyp >= 0) & (lm_of[levels, jnp.maximum(st.hyp, 0)] == lm_of[d, kk])
        )
        hyp = st.hyp.at[d].set(jnp.where(unpaired, -1, kk))
        count = jnp.sum(hyp >= 0).astype(jnp.int32)
        d2 = joint_d2(hyp)
        bound = count + remaining[d]
        feasible = d2 < jnp.where(bound > 0, thresholds[bound], jnp.inf)
        promising = (bound > st.best_count) | ((bound == st.best_count) & (d2 < st.best_d2))
        ok = ~exhausted & ~(~unpaired & jnp.any(taken)) & feasible & promising
        leaf = (remaining[d] == 0) | (d == m - 1)
        # At a leaf bound == count, so "promising" already means "better than the best".
        accept = ok & leaf & ((count == 0) | (d2 < thresholds[count]))
        descend = ok & ~leaf
        best = jnp.where(accept, hyp, st.best)
        best_count = jnp.where(accept, count, st.best_count)
        best_d2 = jnp.where(accept, d2, st.best_d2)
        # Next state: descend into a viable partial hypothesis; backtrack when this return's
        # options are exhausted (or the last one, "unpaired", was just tried); otherwise try
        # the next option of this return.
        back = exhausted | (unpaired & ~descend)
        up = jnp.maximum(d - 1, 0)
        back_option = st.option.at[d].set(0).at[up].add(jnp.where(d > 0, 1, 0))
        back_hyp = st.hyp.at[d].set(-1).at[up].set(jnp.where(d > 0, -1, st.hyp[up]))
        down_option = st.option.at[jnp.minimum(d + 1, m - 1)].set(0)
        next_option = st.option.at[d].add(1)
        option = jnp.where(back, back_option, jnp.where(descend, down_option, next_option))
        hyp_next = jnp.where(back, back_hyp, jnp.where(descend, hyp, st.hyp.at[d].set(-1)))
        depth = jnp.where(back, d - 1, jnp.where(descend, d + 1, d))
        return _Search(depth, option, hyp_next, best, best_count, best_d2, st.nodes + 1)

    def cond(st: _Search):
        return (st.depth >= 0) & (st.nodes < max_nodes)

    start = _Search(
        depth=jnp.zeros((), jnp.int32),
        option=jnp.zeros(m, jnp.int32),
        hyp=jnp.full(m, -1, jnp.int32),
        best=jnp.full(m, -1, jnp.int32),
        best_count=jnp.zeros((), jnp.int32),
        best_d2=jnp.zeros((), dtype),
        nodes=jnp.zeros((), jnp.int32),
    )
    end = jax.lax.while_loop(cond, body, start)
    slot = jnp.where(end.best >= 0, cand[levels, jnp.maximum(end.best, 0)], -1)
    return slot.astype(jnp.int32), end.nodes, (end.depth >= 0) | cand_truncated


def _known(gating: Gating, usable, ids, active, labels) -> tuple[Array, Array, Array]:
    m = ids.shape[0]
    match = active[None, :] & (labels[None, :] == ids[:, None]) & (ids[:, None] >= 0)
    found = jnp.any(match, axis=1)
    slot = jnp.argmax(match, axis=1)
    # A new id claimed by several returns of one step starts one landmark (the first return).
    earlier = jnp.tril(jnp.ones((m, m), dtype=bool), k=-1)
    same_new = (ids[:, None] == ids[None, :]) & usable[None, :] & ~found[None, :]
    duplicate = jnp.any(earlier & same_new, axis=1)
    fuse = usable & found
    new = usable & ~found & (ids >= 0) & ~duplicate
    kind = jnp.where(fuse, Assoc.FUSED, jnp.where(new, Assoc.NEW, Assoc.REJECTED))
    d2 = jnp.take_along_axis(gating.d2, slot[:, None], axis=1)[:, 0]
    return jnp.where(fuse, slot, -1), kind, jnp.where(fuse, d2, jnp.inf)


class Returns(NamedTuple):
    """One step's sonar returns as association sees them (M return slots)."""

    z: Float[ArrayLike, "M 2"]  # (range, bearing)
    valid: Bool[ArrayLike, " M"]  # a return in this slot
    ids: Int[ArrayLike, " M"]  # true landmark ids, for ``"known"`` association (else -1)
    # A static Python bool (build Returns inside the traced function): each landmark gives at
    # most one of these returns (a camera frame, a scan of point features); an unpaired return
    # beside landmarks taken by the others then starts a landmark (ICNN, JCBB).
    exclusive: bool = False


class JointModel(NamedTuple):
    """What JCBB needs beyond the pairwise gating: the belief's covariance and the sonar
    noise, for the joint innovation covariance of a hypothesis."""

    cov: Float[ArrayLike, "n n"]
    r_range: Float[ArrayLike, ""]
    r_bearing: Float[ArrayLike, ""]


def associate(
    method: str,
    gating: Gating,
    returns: Returns,
    active: Bool[ArrayLike, " N"],
    labels: Int[ArrayLike, " N"],
    gate_prob: Float[ArrayLike, ""],
    new_landmark_prob: Float[ArrayLike, ""],
    *,
    joint: JointModel | None = None,
    max_nodes: Int[ArrayLike, ""] | int = 1000,
    max_candidates: int = MAX_CANDIDATES,
) -> Association:
    """Pair the returns of one step with landmark slots; see the module docstring.

    ``active`` and ``labels`` are the map's slots (in use; their true ids for ``"known"``).
    ``joint`` is needed by ``"jcbb"`` only (joint innovation covariances); ``max_nodes`` may be
    traced, ``max_candidates`` is static. ``gating.dof`` (Student-t returns, see :func:`gate`)
    makes every gate the t's quantile of its probability (:func:`gate_quantile`,
    :func:`t_even_quantiles`).
    """
    dof = gating.dof
    z, valid, ids = returns.z, returns.valid, returns.ids
    finite = jnp.all(jnp.isfinite(z), axis=1) & (z[:, 0] > 0)
    usable = valid & finite
    nodes = jnp.zeros((), jnp.int32)
    truncated = jnp.zeros((), bool)
    if method == "known":
        slot, kind, d2 = _known(gating, usable, ids, active, labels)
    elif method in ("nn", "icnn", "jcbb"):
        if method == "nn":
            paired = _nearest_neighbour(gating, usable, gate_prob, dof)
        elif method == "icnn":
            paired = _icnn(gating, usable, gate_prob, dof)
        else:
            if joint is None:
                raise ValueError("association 'jcbb' needs joint (a JointModel)")
            cov, r_range, r_bearing = joint
            paired, nodes, truncated = _jcbb(
                gating, cov, usable, gate_prob, r_range, r_bearing, max_nodes, max_candidates, dof
            )
        slot, kind, d2 = _finish(
            gating, usable, paired, new_landmark_prob, dof, returns.exclusive and method != "nn"
        )
    else:
        raise ValueError(f"unknown association method {method!r}; expected one of {METHODS}")
    kind = jnp.where(valid & ~finite, Assoc.INVALID, kind)
    kind = jnp.where(valid, kind, Assoc.NONE)
    return Association(slot, kind.astype(jnp.int32), d2, nodes, truncated)
