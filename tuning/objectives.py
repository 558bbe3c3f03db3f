"""What the tuner maximizes: loop-detection quality pooled over a batch of missions.

Counts are pooled (summed over missions) before the ratio is taken: a mission without a true
loop then still counts through its false positives, which a mean of per-mission F1 would hide.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jaxtyping import Array, Float

OBJECTIVES = ("f1", "fbeta", "recall_at_precision")


@dataclasses.dataclass(frozen=True)
class Objective:
    """``f1``; ``fbeta`` (``beta`` > 1 favours recall); ``recall_at_precision``: recall while
    precision >= ``min_precision``, below that ``precision - min_precision - 1`` (< 0, rising
    towards feasibility) so that every feasible setting beats every infeasible one."""

    name: str = "f1"
    beta: float = 1.0
    min_precision: float = 0.9

    def __post_init__(self):
        if self.name not in OBJECTIVES:
            raise ValueError(f"unknown objective {self.name!r}; expected one of {OBJECTIVES}")
        if not self.beta > 0:
            raise ValueError(f"beta must be positive, got {self.beta!r}")
        if not 0 <= self.min_precision <= 1:
            raise ValueError(f"min_precision must be in [0, 1], got {self.min_precision!r}")

    def hard(self, tp: Array, fp: Array, fn: Array) -> Float[Array, ...]:
        """The objective from event counts (any leading axes)."""
        tp, fp, fn = (jnp.asarray(a) for a in (tp, fp, fn))
        dtype = jnp.result_type(float)
        tp, fp, fn = tp.astype(dtype), fp.astype(dtype), fn.astype(dtype)
        return self._score(tp, tp + fp, tp + fn)

    def soft(self, tp: Array, n_det: Array, n_ev: Array) -> Float[Array, ...]:
        """The same from soft counts (:func:`jaxslam.loop_closure.smooth_counts`)."""
        return self._score(tp, n_det, n_ev, soft=True)

    def _score(self, tp, n_det, n_ev, soft=False):
        precision = jnp.where(n_det > 0, tp / jnp.maximum(n_det, 1e-9), 1.0)
        recall = jnp.where(n_ev > 0, tp / jnp.maximum(n_ev, 1e-9), 1.0)
        if self.name == "f1":
            denom = n_det + n_ev
            return jnp.where(denom > 0, 2 * tp / jnp.maximum(denom, 1e-9), 1.0)
        if self.name == "fbeta":
            b2 = self.beta**2
            denom = b2 * n_ev + n_det
            return jnp.where(denom > 0, (1 + b2) * tp / jnp.maximum(denom, 1e-9), 1.0)
        gap = precision - self.min_precision
        if soft:  # a smooth penalty: gradients point back into the feasible set
            return recall - 10.0 * jnp.square(jnp.minimum(gap, 0.0))
        return jnp.where(gap >= 0, recall, gap - 1.0)
