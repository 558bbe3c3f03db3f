"""The box of detector thresholds searched, and its map to and from the unit cube.

Searchers work in the unit cube ``[0, 1]^D`` (random, Latin hypercube, grid, CEM) or in its
unconstrained logit (gradient ascent); :meth:`SearchSpace.settings` turns unit points into
:class:`jaxslam.loop_closure.DetectorParams` with a leading candidate axis, the thresholds not
searched taken from a base setting.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxslam.config import NOISE_ALIASES
from jaxslam.ekf import FilterParams
from jaxslam.loop_closure import DetectorParams
from tuning.noise import BIAS_PARAMETERS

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


# ---------------------------------------------------------------------------------------------
# Filter settings: what changes the estimate (searched with ``jaxslam tune --search filter|all``)

# the seven noise sigmas (config name -> NoiseParams field), scaled in log
NOISE_FIELDS = dict(NOISE_ALIASES)
# the bias states' noise (config name = NoiseParams field -> the model's state), scaled in log
BIAS_FIELDS = {name: state for name, (_, _, state) in BIAS_PARAMETERS.items()}
PROBABILITIES = ("gate_prob", "new_landmark_prob")  # association section, in logit
WINDOW = "tentative_window"  # association section, in seconds
FILTER_NAMES = (*NOISE_FIELDS, *PROBABILITIES, WINDOW, *BIAS_FIELDS)
# half-width of the box around the base setting, in the coordinate of each kind: a factor of
# 10 either way for a sigma, of 100 in the odds for a probability, 15 s for the window
DEFAULT_SPANS = {
    **{n: math.log(10.0) for n in (*NOISE_FIELDS, *BIAS_FIELDS)},
    **{n: math.log(100.0) for n in PROBABILITIES},
    WINDOW: 15.0,
}
MIN_STD, MAX_STD = 1e-9, 1e3  # the config's range of a standard deviation
MAX_PROB = 1.0 - 1e-12


def filter_names_for(model) -> tuple[str, ...]:
    """The filter settings searched by default under ``model`` (a
    :class:`jaxslam.contracts.NavModel`): the seven noise sigmas, the two gate probabilities,
    the tentative window, and the noise of each enabled bias state."""
    bias = tuple(n for n, state in BIAS_FIELDS.items() if getattr(model, state, False))
    return (*NOISE_FIELDS, *PROBABILITIES, WINDOW, *bias)


def _kind(name: str) -> str:
    return "logit" if name in PROBABILITIES else "linear" if name == WINDOW else "log"


@dataclasses.dataclass(frozen=True)
class FilterSpace:
    """Filter settings searched around a base config: unit coordinate ``u`` in ``[0, 1]`` moves
    a setting by ``delta = span * (2 u - 1)`` in its own coordinate (a sigma: ``base *
    exp(delta)``, vector sigmas keep their ratios; a probability: its logit plus ``delta``; the
    tentative window: plus ``delta`` seconds, at least 0). ``u = 0.5`` is the base exactly, so
    the base config is one point of the space whatever it is (the box follows the user's
    config, not this project's simulator). ``new_landmark_prob`` is kept at or above
    ``gate_prob``. An empty space (no names) is the base alone."""

    names: tuple[str, ...] = ()
    spans: tuple[float, ...] = ()

    def __post_init__(self):
        unknown = sorted(set(self.names) - set(FILTER_NAMES))
        if unknown:
            raise ValueError(f"cannot search {unknown}; searchable: {FILTER_NAMES}")
        if len(self.names) != len(self.spans) or len(set(self.names)) != len(self.names):
            raise ValueError("names (each once) and spans need the same length")
        for n, s in zip(self.names, self.spans, strict=True):
            if not (np.isfinite(s) and s > 0):
                raise ValueError(f"the span of {n} must be finite and positive, got {s}")

    @classmethod
    def of(cls, names=None, spans: dict | None = None, model=None) -> FilterSpace:
        """The space of ``names`` (default :func:`filter_names_for` ``model``) with
        :data:`DEFAULT_SPANS`, overridden by ``spans``."""
        names = filter_names_for(model) if names is None else tuple(names)
        unknown = sorted(set(names) - set(FILTER_NAMES))
        if unknown:
            raise ValueError(f"cannot search {unknown}; searchable: {FILTER_NAMES}")
        s = {**DEFAULT_SPANS, **(spans or {})}
        return cls(names, tuple(float(s[n]) for n in names))

    @property
    def dim(self) -> int:
        """The number of searched filter settings."""
        return len(self.names)

    def base_unit(self) -> np.ndarray:
        """The unit point of the base setting (0.5 on every axis)."""
        return np.full(self.dim, 0.5)

    def _deltas(self, unit, xp):
        spans = xp.asarray(self.spans, unit.dtype).reshape((1,) * (unit.ndim - 1) + (-1,))
        return spans * (2.0 * xp.clip(unit, 0.0, 1.0) - 1.0)

    def params(self, unit: Float[Array, "K D"], base: FilterParams) -> FilterParams:
        """Filter parameters, one setting per row of ``unit`` (traced; a leading K axis)."""
        unit = jnp.asarray(unit)
        k = unit.shape[0]
        delta = self._deltas(unit, jnp) if self.dim else unit
        dtype = jnp.asarray(base.gate_prob).dtype
        leaves = {}
        for i, name in enumerate(self.names):
            leaves[name] = _moved(name, _base_leaf(base, name), delta[:, i].astype(dtype), jnp)
        noise = base.noise._replace(
            **{NOISE_FIELDS.get(n, n): v for n, v in leaves.items() if _kind(n) == "log"}
        )
        tiled = jax.tree.map(lambda a: jnp.broadcast_to(a, (k, *jnp.shape(a))), base)
        out = tiled._replace(
            noise=jax.tree.map(
                lambda a, t: jnp.broadcast_to(a, t.shape).astype(t.dtype), noise, tiled.noise
            ),
            **{
                n: jnp.broadcast_to(leaves[n], (k,)).astype(dtype)
                for n in (*PROBABILITIES, WINDOW)
                if n in leaves
            },
        )
        return out._replace(new_landmark_prob=jnp.maximum(out.new_landmark_prob, out.gate_prob))

    def changes(self, unit_row, cfg) -> dict:
        """The config sections (``{"noise": ..., "association": ...}``) of one unit point, from
        the base ``cfg`` (a :class:`jaxslam.config.Config`) in float64, as ``TUNED.json``
        writes them; ``cfg.updated(changes)`` filters as :meth:`params` of the same point."""
        unit = np.asarray(unit_row, np.float64).reshape(-1)
        delta = self._deltas(unit, np) if self.dim else unit
        noise, assoc = {}, {}
        for i, name in enumerate(self.names):
            if _kind(name) == "log":
                value = np.asarray(getattr(cfg.noise, name), np.float64)
                moved = _moved(name, value, delta[i], np)
                noise[name] = moved.tolist() if moved.ndim else float(moved)
            else:
                value = np.asarray(getattr(cfg.association, name), np.float64)
                assoc[name] = float(_moved(name, value, delta[i], np))
        if "gate_prob" in assoc or "new_landmark_prob" in assoc:
            gate = assoc.get("gate_prob", cfg.association.gate_prob)
            new = assoc.get("new_landmark_prob", cfg.association.new_landmark_prob)
            if new < gate:
                assoc["new_landmark_prob"] = gate
        return {k: v for k, v in (("noise", noise), ("association", assoc)) if v}

    def as_dict(self, unit_row, cfg) -> dict[str, float | list[float]]:
        """One unit point as ``{setting name: value}``."""
        ch = self.changes(unit_row, cfg)
        flat = {**ch.get("noise", {}), **ch.get("association", {})}
        return {n: flat.get(n, getattr(cfg.association, n, None)) for n in self.names}


def _base_leaf(base: FilterParams, name: str):
    if name in NOISE_FIELDS:
        return getattr(base.noise, NOISE_FIELDS[name])
    if name in BIAS_FIELDS:
        return getattr(base.noise, name)
    return getattr(base, name)


def _moved(name: str, value, delta, xp):
    """``value`` moved by ``delta`` in the coordinate of ``name``'s kind (exactly ``value``
    where ``delta`` is 0)."""
    kind = _kind(name)
    if kind == "log":  # a sigma; 0 (a constant bias state) stays 0
        if xp.ndim(value) and xp.ndim(delta):  # a vector sigma, one delta per setting
            value, delta = value[None, :], delta[:, None]
        return xp.where(value > 0, xp.clip(value * xp.exp(delta), MIN_STD, MAX_STD), value)
    if kind == "logit":
        p = xp.clip(value, 1e-300, MAX_PROB)
        moved = 1.0 / (1.0 + (1.0 - p) / p * xp.exp(-delta))
        return xp.where(delta == 0, value, xp.clip(moved, 1e-12, MAX_PROB))
    return xp.maximum(value + delta, 0.0)
