"""A tuning problem: B missions filtered once, reduced to what the detector needs.

The filter runs once per mission (the detector thresholds do not change the estimate in
``monitor`` mode); each mission is then reduced to a threshold-independent
:class:`jaxslam.loop_closure.DetectionTable` plus its true loop events, so that scoring K
settings costs K cheap passes over the tables, never K filter runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxslam import loop_closure as lc
from jaxslam import pipeline, sim
from jaxslam.config import Config
from jaxslam.contracts import FilterOptions
from jaxslam.defaults import DETECTOR as _D
from jaxslam.logs import read_npz_arrays
from jaxslam.outputs import atomic_file


class LoopProblem(NamedTuple):
    """Filter outputs of B missions as detection tables, with their true loop events."""

    tables: lc.DetectionTable  # leading mission axis B
    events: Float[Array, "B E 2"]  # true loop events (start, end) [s], padded
    event_valid: Bool[Array, "B E"]
    tol: Float[Array, ""]  # [s] of the event scoring

    @property
    def missions(self) -> int:
        """The number of missions B."""
        return int(self.events.shape[0])

    @property
    def n_events(self) -> int:
        """The number of true loop events over all missions."""
        return int(np.sum(np.asarray(self.event_valid)))


def pad_tables(tables: list[lc.DetectionTable]) -> lc.DetectionTable:
    """Stack per-mission (or per-chunk, with a leading axis) tables, padded to one capacity."""
    tables = [jax.tree.map(np.asarray, t) for t in tables]
    tables = [t if t.t.ndim == 2 else jax.tree.map(lambda a: a[None], t) for t in tables]
    cap = max(t.t.shape[1] for t in tables)

    def pad(t: lc.DetectionTable) -> lc.DetectionTable:
        extra = cap - t.t.shape[1]
        if extra == 0:
            return t

        def widen(a, fill):
            shape = (a.shape[0], extra) + a.shape[2:]
            return np.concatenate([a, np.full(shape, fill, a.dtype)], axis=1)

        return t._replace(
            t=np.concatenate([t.t, np.repeat(t.t[:, -1:], extra, axis=1)], axis=1),
            valid=widen(t.valid, False),
            step=widen(t.step, -1),
            travelled=widen(t.travelled, 0.0),
            placed=widen(t.placed, False),
            fused=widen(t.fused, False),
            age=widen(t.age, -np.inf),
            deviation=widen(t.deviation, np.inf),
            filled=widen(t.filled, False),
        )

    padded = [pad(t) for t in tables]
    return jax.tree.map(lambda *a: np.concatenate(a), *padded)


def pad_events(events: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Events of several missions in one (B, E, 2) array with a validity mask."""
    e_max = max(1, max(len(e) for e in events))
    out = np.zeros((len(events), e_max, 2))
    valid = np.zeros((len(events), e_max), bool)
    for i, e in enumerate(events):
        e = np.asarray(e, float).reshape(-1, 2)
        out[i, : len(e)] = e
        valid[i, : len(e)] = True
    return out, valid


def from_outputs(
    outputs,
    events: list[np.ndarray],
    *,
    n_max: int,
    options: FilterOptions,
    anchor_spacing: float = _D["anchor_spacing"],
    tol: float = _D["tol"],
) -> LoopProblem:
    """A problem from filter outputs with a leading mission axis (``StepOutputs``); the
    detector's anchor and buffer are those of ``options``."""
    inputs = lc.inputs_from_outputs(outputs)
    capacity = lc.table_capacity(inputs)
    build = jax.vmap(
        partial(
            lc.build_table,
            capacity=capacity,
            n_max=n_max,
            anchor=options.anchor,
            buffer=options.buffer,
            anchor_spacing=anchor_spacing,
        )
    )
    tables = build(inputs)
    ev, valid = pad_events(events)
    return LoopProblem(jax.tree.map(np.asarray, tables), ev, valid, np.asarray(tol, np.float64))


def auto_n_max(scenario: str, config: sim.SimConfig) -> int:
    """Room for the scenario's true landmarks and some tentative clutter ones."""
    return 16 * ((sim.n_landmarks(scenario, config) + 40) // 16 + 1)


def simulate(
    scenario: str,
    cfg: Config,
    *,
    missions: int,
    seed: int,
    n_max: int | None = None,
    chunk: int = 16,
    progress: Callable[[int, int, float], None] | None = None,
) -> LoopProblem:
    """Simulate ``missions`` missions of ``scenario`` (mission i: ``fold_in(key(seed), i)``),
    filter each once with ``cfg`` (:func:`jaxslam.pipeline.simulate_and_filter`) and build the
    problem."""
    sim_cfg = cfg.sim
    det = cfg.detector
    n_max = n_max or auto_n_max(scenario, sim_cfg)
    tables, events = [], []
    start = time.perf_counter()
    for lo in range(0, missions, chunk):
        idx = np.arange(lo, min(missions, lo + chunk))
        batch, _, out = pipeline.simulate_and_filter(cfg, scenario, idx, seed, n_max=n_max)
        for b in range(idx.size):
            mission = jax.tree.map(lambda a, b=b: a[b], batch)
            events.append(sim.mission_loop_truth(mission, sim_cfg).events)
        part = from_outputs(
            out,
            events[-idx.size :],
            n_max=n_max,
            options=cfg.options(),
            anchor_spacing=det.anchor_spacing,
            tol=det.tol,
        )
        tables.append(part.tables)
        if progress is not None:
            progress(int(idx[-1]) + 1, missions, time.perf_counter() - start)
    ev, valid = pad_events(events)
    return LoopProblem(pad_tables(tables), ev, valid, np.asarray(det.tol, np.float64))


def save(problem: LoopProblem, path: Path) -> None:
    """Write to ``path`` (.npz) atomically."""
    arrays = {f"tables.{k}": np.asarray(v) for k, v in problem.tables._asdict().items()}
    arrays.update(
        events=np.asarray(problem.events),
        event_valid=np.asarray(problem.event_valid),
        tol=np.asarray(problem.tol),
    )
    with atomic_file(path, suffix=".npz") as tmp:  # named after this process
        np.savez(tmp, **arrays)


def load(path: Path) -> LoopProblem:
    """Read what :func:`save` wrote (nothing is unpickled); ValueError for anything else: not
    an .npz archive, missing arrays, non-numeric arrays or disagreeing mission counts."""
    names = [f"tables.{k}" for k in lc.DetectionTable._fields] + ["events", "event_valid", "tol"]
    try:
        a = read_npz_arrays(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"not a saved problem ({e})") from None
    missing = [k for k in names if k not in a]
    if missing:
        raise ValueError(f"not a saved problem (missing {', '.join(missing[:3])})")
    a = {k: a[k] for k in names}
    for k, v in a.items():
        if v.dtype.kind not in "biuf":
            raise ValueError(f"not a saved problem ('{k}' has dtype {v.dtype})")
    batch = {v.shape[0] if v.ndim else None for k, v in a.items() if k != "tol"}
    if len(batch) != 1 or None in batch or a["tol"].ndim != 0:
        raise ValueError("not a saved problem (its arrays disagree in shape)")
    tables = lc.DetectionTable(**{k: a[f"tables.{k}"] for k in lc.DetectionTable._fields})
    return LoopProblem(tables, a["events"], a["event_valid"], a["tol"])
