"""Data association for sonar returns: vectorized Mahalanobis gating (eq. 5) and pairing.

Everything here is one batched computation over the m returns of a step and all N landmark
slots; no Python loop, no per-pair dispatch. The filter calls :func:`associate` only, so new
methods (ICNN, JCBB) slot in behind the same boundary.

Methods:
- ``"nn"``: gated nearest neighbour. A return is fused with the landmark of smallest squared
  Mahalanobis distance when that distance is below ``chi2(gate_prob)``; it starts a new
  landmark when it lies beyond ``chi2(new_landmark_prob)`` of every landmark; in between it is
  ambiguous and rejected (two gates, so clutter near the map does not spawn duplicates).
- ``"known"``: the true ``landmark_id`` of each return picks the landmark (simulation, scoring,
  and the reference tests). Clutter (id -1) is rejected.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from jaxslam import models

METHODS = ("nn", "known")


class Assoc(IntEnum):
    """What happened to a sonar return slot in one step."""

    NONE = 0  # empty slot (no return)
    FUSED = 1  # fused with an existing landmark
    NEW = 2  # started a new landmark
    REJECTED = 3  # ambiguous (between the gates), clutter or duplicate (known mode)
    OVERFLOW = 4  # would start a landmark but the map is full (N_max)
    INVALID = 5  # non-finite or non-positive reading, skipped


class Gating(NamedTuple):
    """Innovations of every return against every landmark slot, and their statistics."""

    predicted: Float[Array, "N 2"]
    h_pose: Float[Array, "N 2 3"]
    h_landmark: Float[Array, "N 2 2"]
    innovation: Float[Array, "M N 2"]
    innovation_cov: Float[Array, "N 2 2"]
    d2: Float[Array, "M N"]  # squared Mahalanobis distance, +inf for inactive slots


class Association(NamedTuple):
    slot: Int[Array, " M"]  # landmark slot fused with (FUSED), else -1
    kind: Int[Array, " M"]  # an :class:`Assoc` code
    d2: Float[Array, " M"]  # squared Mahalanobis distance to the chosen / nearest landmark


def chi2_2dof(prob: Array) -> Array:
    """Chi-square quantile for 2 degrees of freedom (closed form, differentiable)."""
    return -2.0 * jnp.log1p(-prob)


def landmark_blocks(cov: Float[Array, "n n"], n_max: int):
    """Pose-landmark cross blocks (N, 3, 2) and landmark diagonal blocks (N, 2, 2) of ``cov``."""
    p_pl = cov[0:3, models.POSE_DIM :].reshape(3, n_max, 2).transpose(1, 0, 2)
    idx = models.POSE_DIM + 2 * jnp.arange(n_max)[:, None] + jnp.arange(2)[None, :]
    p_ll = cov[idx[:, :, None], idx[:, None, :]]
    return p_pl, p_ll


def gate(
    mean: Float[Array, " n"],
    cov: Float[Array, "n n"],
    active: Bool[Array, " N"],
    z: Float[Array, "M 2"],
    r_range: Float[Array, ""],
    r_bearing: Float[Array, ""],
) -> Gating:
    """Innovations, covariances S and D^2 = v' S^-1 v (eq. 5) of all return-landmark pairs."""
    n_max = active.shape[0]
    pose3 = mean[0:3]
    landmarks = mean[models.POSE_DIM :].reshape(n_max, 2)
    predicted = jax.vmap(models.sonar, (None, 0))(pose3, landmarks)
    h_pose, h_lm = jax.vmap(models.sonar_jacobians, (None, 0))(pose3, landmarks)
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
    return Gating(predicted, h_pose, h_lm, innovation, s, d2)


def _nearest_neighbour(gating: Gating, usable, gate_prob, new_landmark_prob) -> Association:
    best = jnp.argmin(gating.d2, axis=1)
    dmin = jnp.min(gating.d2, axis=1)
    fuse = usable & (dmin < chi2_2dof(gate_prob))
    new = usable & (dmin > chi2_2dof(new_landmark_prob))
    kind = jnp.where(fuse, Assoc.FUSED, jnp.where(new, Assoc.NEW, Assoc.REJECTED))
    return Association(jnp.where(fuse, best, -1), kind, dmin)


def _known(gating: Gating, usable, ids, active, labels) -> Association:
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
    return Association(jnp.where(fuse, slot, -1), kind, jnp.where(fuse, d2, jnp.inf))


def associate(
    method: str,
    gating: Gating,
    z: Float[Array, "M 2"],
    valid: Bool[Array, " M"],
    ids: Int[Array, " M"],
    active: Bool[Array, " N"],
    labels: Int[Array, " N"],
    gate_prob: Float[Array, ""],
    new_landmark_prob: Float[Array, ""],
) -> Association:
    """Pair the returns of one step with landmark slots; see the module docstring."""
    finite = jnp.all(jnp.isfinite(z), axis=1) & (z[:, 0] > 0)
    usable = valid & finite
    if method == "nn":
        out = _nearest_neighbour(gating, usable, gate_prob, new_landmark_prob)
    elif method == "known":
        out = _known(gating, usable, ids, active, labels)
    else:
        raise ValueError(f"unknown association method {method!r}; expected one of {METHODS}")
    kind = jnp.where(valid & ~finite, Assoc.INVALID, out.kind)
    kind = jnp.where(valid, kind, Assoc.NONE)
    return Association(out.slot, kind.astype(jnp.int32), out.d2)
