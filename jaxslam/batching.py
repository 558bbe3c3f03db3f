"""How a function is mapped over a leading axis of missions: ``vmap`` or ``lax.map``.

``vmap`` turns the filter's ``lax.cond`` (skip an update on steps without readings) into a
select that computes both branches, and batches large covariances that then no longer fit in
cache. On a CPU that costs more than vectorization gains once the state is large: measured on
this project's 2-core machine (``experiments/`` benchmarks, float64, M = 4, 8 missions),
``vmap`` / ``lax.map`` gave 35k / 33k mission-steps/s at N_max = 16 and 5.4k / 8.3k at
N_max = 64. ``"auto"`` therefore uses ``vmap`` on accelerators and on the CPU for small maps,
and ``lax.map`` (one mission after another, inside the same compiled program) otherwise.
"""

from __future__ import annotations

from collections.abc import Callable

import jax

MODES = ("auto", "vmap", "map")
CPU_VMAP_MAX_LANDMARKS = 24  # at or below this N_max vmap wins on a CPU


def resolve(mode: str, n_max: int, platform: str | None = None) -> str:
    """The concrete mode (``"vmap"`` or ``"map"``) for ``mode`` on ``platform``."""
    if mode not in MODES:
        raise ValueError(f"unknown batch mode {mode!r}; expected one of {MODES}")
    if mode != "auto":
        return mode
    platform = platform or jax.default_backend()
    if platform != "cpu" or n_max <= CPU_VMAP_MAX_LANDMARKS:
        return "vmap"
    return "map"


def over_missions(fn: Callable, mode: str) -> Callable:
    """``fn`` of one mission's arrays -> ``fn`` of arrays with a leading mission axis."""
    if mode == "vmap":
        return jax.vmap(fn)
    if mode == "map":
        return lambda *args: jax.lax.map(lambda a: fn(*a), args)
    raise ValueError(f"batch mode must be 'vmap' or 'map', got {mode!r}")
