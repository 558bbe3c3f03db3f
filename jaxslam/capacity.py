"""Landmark capacity that follows the map: a ladder of capacities and the belief moved between
rungs.

The filter's cost per step grows with the square of the state size ``nav_dim + 2 n_max``,
whatever the number of landmarks mapped, and at a few hundred slots a step is bound by
streaming the covariance through memory. :func:`jaxslam.runner.run_segments` therefore runs a
mission at the smallest rung of :func:`ladder` that holds its map and pads the belief to the
next rung when the map grows (:func:`resize`): the configured ``n_max`` is a ceiling, not a
cost. A belief padded with free slots gives the same filter as the smaller one, step for step:
free slots are masked everywhere, new landmarks take the lowest free slots, and no sum runs
over the slots (tested against the full-capacity filter in float64).

Pure numpy/JAX on pytrees of arrays, with or without leading batch axes; nothing here is
traced inside the filter.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.ekf import Belief

# The smallest capacity of the ladder: below 64 slots a step is bound by per-operation overhead
# (measured on a 2-core CPU: 118 us a step at 32 slots, 97 at 64, 221 at 128, 562 at 256), so
# a smaller rung would cost a compile and save nothing.
FIRST_RUNG = 64


def ladder(ceiling: int, first: int | None = None) -> tuple[int, ...]:
    """The capacities a run may use under ``ceiling``: ``first`` (default
    :data:`FIRST_RUNG`) times 1, 1.5, 2, 3, 4, 6, ... (each rung at most 1.5 times the one
    before, so a map never runs in more than 1.5**2 = 2.25 times the work it needs), then
    ``ceiling`` itself (always the last rung; the only one when ``ceiling <= first``)."""
    if ceiling < 1:
        raise ValueError(f"the capacity ceiling must be at least 1 slot, got {ceiling}")
    first = FIRST_RUNG if first is None else int(first)
    rungs, n = [], first
    while n < ceiling:
        rungs.append(n)
        if n >= 2 and n * 3 // 2 < ceiling:  # the rung between n and 2 n
            rungs.append(n * 3 // 2)
        n *= 2
    return (*sorted(set(rungs)), int(ceiling))


def rung_for(slots: int, ceiling: int, first: int | None = None) -> int:
    """The smallest rung of ``ladder(ceiling, first)`` with at least ``slots`` slots (the
    ceiling if none is that large)."""
    return next((r for r in ladder(ceiling, first) if r >= slots), int(ceiling))


def next_rung(current: int, ceiling: int, first: int | None = None) -> int:
    """The rung above ``current`` (``current`` itself at the ceiling)."""
    return next((r for r in ladder(ceiling, first) if r > current), int(ceiling))


def slots_in_use(belief: Belief) -> int:
    """One more than the highest active slot over every mission of ``belief`` (any leading
    batch axes): the smallest capacity the belief can be cut to without losing a landmark.
    A concrete value (also under ``jax.grad``, whose primal values are known)."""
    active = jnp.any(jnp.reshape(belief.active, (-1, belief.active.shape[-1])), axis=0)
    last = jnp.max(jnp.where(active, jnp.arange(active.shape[0]) + 1, 0))
    return int(last)


def resize(belief: Belief, n_max: int) -> Belief:
    """``belief`` with ``n_max`` landmark slots: free slots appended (zero mean, zero
    covariance, inactive, ids -1: as :func:`jaxslam.ekf.init_belief` leaves them), or free
    slots at the end cut off. Works on leading batch axes; raises ValueError if a slot that
    would be cut is in use."""
    old = belief.n_max
    if n_max == old:
        return belief
    if n_max < 1:
        raise ValueError(f"n_max must be at least 1 slot, got {n_max}")
    used = slots_in_use(belief) if n_max < old else 0
    if used > n_max:
        raise ValueError(
            f"cannot cut the belief to {n_max} landmark slots: slot {used - 1} is in use"
        )
    n = belief.nav_dim + 2 * n_max

    def trailing(a, axes, size, fill=0):
        """``a`` with each of its last ``axes`` axes cut or padded to ``size``."""
        for k in range(1, axes + 1):
            a = _fit(a, a.ndim - k, size, fill)
        return a

    def slot_axis(a, fill=0):
        """``a`` (slots, then per-slot values) cut or padded along its slot axis."""
        return _fit(a, a.ndim - 2, n_max, fill)

    return belief._replace(
        mean=trailing(belief.mean, 1, n),
        cov=trailing(belief.cov, 2, n),
        active=trailing(belief.active, 1, n_max, False),
        label=trailing(belief.label, 1, n_max, -1),
        uid=trailing(belief.uid, 1, n_max, -1),
        first_seen_t=trailing(belief.first_seen_t, 1, n_max),
        first_seen_pose=slot_axis(belief.first_seen_pose),
        obs_count=trailing(belief.obs_count, 1, n_max),
        first_landmarks=slot_axis(belief.first_landmarks),
    )


def _fit(a, axis: int, size: int, fill):
    """``a`` cut or padded with ``fill`` to ``size`` along ``axis`` (same array type)."""
    xp = np if isinstance(a, np.ndarray) else jnp
    have = a.shape[axis]
    if size <= have:
        return (
            jax.lax.slice_in_dim(a, 0, size, axis=axis)
            if xp is jnp
            else a.take(np.arange(size), axis=axis)
        )
    widths = [(0, 0)] * a.ndim
    widths[axis] = (0, size - have)
    return xp.pad(a, widths, constant_values=fill)
