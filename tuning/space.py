"""The box of detector thresholds searched, and its map to and from the unit cube.

Searchers work in the unit cube ``[0, 1]^D`` (random, Latin hypercube, grid, CEM) or in its
unconstrained logit (gradient ascent); :meth:`SearchSpace.settings` turns unit points into
:class:`jaxslam.loop_closure.DetectorParams` with a leading candidate axis, the thresholds not
searched taken from a base setting.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam.loop_closure import DetectorParams

NAMES = ("dt1", "dt2", "dt3", "dist", "dist_fraction")
UNITS = {"dt1": "s", "dt2": "s", "dt3": "s", "dist": "m", "dist_fraction": "1"}
DEFAULT_BOUNDS = {
    "dt1": (0.0, 600.0),
    "dt2": (10.0, 600.0),
    "dt3": (10.0, 1200.0),
    "dist": (0.0, 30.0),
    "dist_fraction": (0.0, 0.05),
}


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """Box bounds of the searched thresholds; searchers work in the unit cube."""

    names: tuple[str, ...] = NAMES
    lower: tuple[float, ...] = tuple(DEFAULT_BOUNDS[n][0] for n in NAMES)
    upper: tuple[float, ...] = tuple(DEFAULT_BOUNDS[n][1] for n in NAMES)

    def __post_init__(self):
        unknown = set(self.names) - set(NAMES)
        if unknown:
            raise ValueError(f"cannot search {sorted(unknown)}; searchable: {NAMES}")
        if not len(self.names) == len(self.lower) == len(self.upper) or not self.names:
            raise ValueError("names, lower and upper need the same, non-zero length")
        for n, lo, hi in zip(self.names, self.lower, self.upper, strict=True):
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"bounds of {n} must be finite with lower < upper: {lo}, {hi}")

    @classmethod
    def of(cls, names=NAMES, bounds: dict | None = None) -> SearchSpace:
        """The space of ``names`` with default bounds, overridden by ``bounds``."""
        unknown = sorted(set(names) - set(NAMES))
        if unknown:
            raise ValueError(f"cannot search {unknown}; searchable: {NAMES}")
        b = {**DEFAULT_BOUNDS, **(bounds or {})}
        return cls(tuple(names), tuple(b[n][0] for n in names), tuple(b[n][1] for n in names))

    @property
    def dim(self) -> int:
        """The number of searched thresholds."""
        return len(self.names)

    def values(self, unit: Float[Array, "K D"]) -> Float[Array, "K D"]:
        """Unit-cube points as threshold values (clipped to the box)."""
        lo = jnp.asarray(self.lower, unit.dtype)[None, :]
        hi = jnp.asarray(self.upper, unit.dtype)[None, :]
        return lo + (hi - lo) * jnp.clip(unit, 0.0, 1.0)

    def settings(self, unit: Float[Array, "K D"], base: DetectorParams) -> DetectorParams:
        """Detector settings, one per row of ``unit`` (traced)."""
        vals = self.values(unit)
        k = unit.shape[0]
        fields = {
            name: jnp.broadcast_to(jnp.asarray(getattr(base, name), unit.dtype), (k,))
            for name in DetectorParams._fields
            if name != "rules"
        }
        for i, name in enumerate(self.names):
            fields[name] = vals[:, i]
        rules = jnp.broadcast_to(jnp.asarray(base.rules, bool), (k, 5))
        return DetectorParams(**fields, rules=rules)

    def unit_of(self, params: DetectorParams) -> np.ndarray:
        """The unit-cube point of one setting (clipped into the box)."""
        v = np.array([float(getattr(params, n)) for n in self.names])
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        return np.clip((v - lo) / (hi - lo), 0.0, 1.0)

    def as_dict(self, unit_row) -> dict[str, float]:
        """One unit-cube point as ``{threshold name: value}``."""
        vals = np.asarray(self.values(jnp.asarray(unit_row, jnp.float64)[None, :]))[0]
        return {n: float(v) for n, v in zip(self.names, vals, strict=True)}


def random_points(key: Array, k: int, dim: int) -> np.ndarray:
    """``k`` uniform points in the unit cube."""
    return np.asarray(jax.random.uniform(key, (k, dim), jnp.float64))


def latin_hypercube(key: Array, k: int, dim: int) -> np.ndarray:
    """``k`` points, one in each of the ``k`` slices of every axis (Latin hypercube)."""
    k_perm, k_jit = jax.random.split(key)
    perms = jax.vmap(lambda kk: jax.random.permutation(kk, k))(jax.random.split(k_perm, dim))
    jitter = jax.random.uniform(k_jit, (dim, k), jnp.float64)
    return np.asarray(((perms + jitter) / k).T)


def grid_points(k: int, dim: int) -> np.ndarray:
    """A full grid of about ``k`` points (``round(k ** (1/D))`` per axis, at least 2)."""
    per = max(2, int(round(k ** (1.0 / dim))))
    axes = [np.linspace(0.0, 1.0, per)] * dim
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
