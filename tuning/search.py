"""Searchers for the detector thresholds over a :class:`~tuning.problem.LoopProblem`.

- ``random``, ``lhs`` (Latin hypercube) and ``grid``: K candidate settings scored against all B
  missions in jitted calls of a fixed chunk of candidates, so any K compiles once;
- ``grad``: Adam (optax) on the smooth detector's objective in the logit of the unit box,
  from several starts, the temperature annealed geometrically; every few steps the iterates
  are scored with the hard detector, and the best hard score along the way is kept;
- ``cem``: the cross-entropy method, a population search (Gaussian in the unit box refitted to
  the elite fifth of each generation), scored by the same vectorized evaluator.

Every searcher is a sequence of rounds; after each round it hands its whole state (plain
JSON: lists and numbers) to ``checkpoint``, and a search started with that state resumes
where it stopped. The default setting is always among the candidates scored first, so the
best found is never worse than it on the training missions.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxslam import loop_closure as lc
from tuning import space as space_mod
from tuning.objectives import Objective
from tuning.problem import LoopProblem
from tuning.space import SearchSpace

METHODS = ("random", "lhs", "grid", "grad", "cem")


@partial(jax.jit, static_argnames=("space",))
def _counts_chunk(tables, events, event_valid, tol, base, unit, space: SearchSpace):
    """(tp, fp, fn) pooled over the missions, for each row of ``unit``."""
    settings = space.settings(unit, base)

    def one_setting(p):
        def one_mission(table, ev, ev_valid):
            d = lc.detect_table(p, table)
            s = lc.score_events(d, table.t, ev, ev_valid, tol)
            return jnp.stack([s.tp, s.fp, s.fn])

        return jnp.sum(jax.vmap(one_mission)(tables, events, event_valid), axis=0)

    return jax.vmap(one_setting)(settings)


@partial(jax.jit, static_argnames=("space", "objective"))
def _smooth_value_and_grad(
    tables, events, event_valid, tol, base, logits, temperature, space, objective
):
    """Soft objective and its gradient in the logits, one start after another (lax.map keeps
    the memory of one start's backward pass)."""

    def value(u):
        p = jax.tree.map(lambda a: a[0], space.settings(jax.nn.sigmoid(u)[None, :], base))

        def one_mission(table, ev, ev_valid):
            intensity = lc.smooth_table(p, table, temperature)
            return jnp.stack(lc.smooth_counts(intensity, table.t, ev, ev_valid, tol))

        c = jnp.sum(jax.vmap(one_mission)(tables, events, event_valid), axis=0)
        return objective.soft(c[0], c[1], c[2])

    return jax.lax.map(jax.value_and_grad(value), logits)


class Evaluator:
    """Scores unit-box candidates on a problem; counts every candidate it scores."""

    def __init__(
        self,
        problem: LoopProblem,
        space: SearchSpace,
        objective: Objective,
        base: lc.DetectorParams,
        chunk: int | None = None,
        memory_elements: float = 4e7,
    ):
        self.problem = jax.tree.map(jnp.asarray, problem)
        self.space, self.objective = space, objective
        self.base = lc.cast_params(base, self.problem.tables.t.dtype)
        per = int(np.prod(problem.tables.age.shape))  # B * S * M * E
        self.chunk = chunk or int(max(1, min(64, memory_elements // max(per, 1))))
        self.evaluations = 0

    def counts(self, unit: np.ndarray) -> np.ndarray:
        """The (tp, fp, fn) of each setting (rows of ``unit``) over the problem's missions."""
        unit = np.atleast_2d(np.asarray(unit, np.float64))
        k = unit.shape[0]
        pad = (-k) % self.chunk
        padded = np.concatenate([unit, np.repeat(unit[-1:], pad, axis=0)]) if pad else unit
        pr = self.problem
        dtype = pr.tables.t.dtype
        out = [
            np.asarray(
                _counts_chunk(
                    pr.tables,
                    pr.events,
                    pr.event_valid,
                    pr.tol,
                    self.base,
                    jnp.asarray(padded[i : i + self.chunk], dtype),
                    self.space,
                )
            )
            for i in range(0, padded.shape[0], self.chunk)
        ]
        self.evaluations += k
        return np.concatenate(out)[:k]

    def scores(self, unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The hard objective of each setting, and its (tp, fp, fn)."""
        c = self.counts(unit)
        return np.asarray(self.objective.hard(c[:, 0], c[:, 1], c[:, 2])), c

    def smooth(self, logits: np.ndarray, temperature: float) -> tuple[np.ndarray, np.ndarray]:
        """The smooth objective at ``temperature`` and its gradient in the logits."""
        pr = self.problem
        dtype = pr.tables.t.dtype
        v, g = _smooth_value_and_grad(
            pr.tables,
            pr.events,
            pr.event_valid,
            pr.tol,
            self.base,
            jnp.asarray(logits, dtype),
            jnp.asarray(temperature, dtype),
            self.space,
            self.objective,
        )
        return np.asarray(v), np.asarray(g)


class SearchResult(NamedTuple):
    """The best setting a searcher found, and every setting it scored."""

    method: str
    best: dict[str, float]  # the searched thresholds of the best setting
    best_unit: np.ndarray
    score: float  # its objective on the problem searched
    counts: tuple[int, int, int]  # its (tp, fp, fn)
    history: dict[str, np.ndarray]  # per scored candidate: unit, score, round, best_so_far
    evaluations: int  # hard-detector settings scored (each against every mission)
    gradient_evaluations: int  # smooth objective + gradient evaluations (grad only)
    seconds: float


def _new_state(method: str, seed: int, **extra) -> dict[str, Any]:
    return {
        "method": method,
        "seed": seed,
        "round": 0,
        "done": False,
        "unit": [],
        "score": [],
        "counts": [],
        "rounds": [],
        "evaluations": 0,
        "gradient_evaluations": 0,
        "seconds": 0.0,
        **extra,
    }


def _is_num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_state(state, method: str, seed: int) -> str | None:
    """What is wrong with a saved search ``state`` (a JSON value) for resuming ``method`` with
    ``seed``, or None when :func:`search` can resume it: the keys of a fresh state with their
    types, the per-evaluation lists of equal length, and the method's own entries."""
    if not isinstance(state, dict):
        return f"expected a JSON object, got {type(state).__name__}"
    if state.get("method") != method or state.get("seed") != seed:
        return (
            f"the saved search is of method {state.get('method')!r}, seed "
            f"{state.get('seed')!r}, not {method!r}, {seed!r}"
        )
    checks = {
        "round": lambda v: _is_int(v) and v >= 0,
        "done": lambda v: isinstance(v, bool),
        "unit": lambda v: (
            isinstance(v, list) and all(isinstance(r, list) and all(map(_is_num, r)) for r in v)
        ),
        "score": lambda v: (
            isinstance(v, list)
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        ),
        "counts": lambda v: (
            isinstance(v, list)
            and all(isinstance(r, list) and len(r) == 3 and all(map(_is_int, r)) for r in v)
        ),
        "rounds": lambda v: isinstance(v, list) and all(map(_is_int, v)),
        "evaluations": lambda v: _is_int(v) and v >= 0,
        "gradient_evaluations": lambda v: _is_int(v) and v >= 0,
        "seconds": lambda v: _is_num(v) and v >= 0,
        # the method's own entries, where present
        "mean": lambda v: isinstance(v, list) and all(map(_is_num, v)),
        "std": lambda v: isinstance(v, list) and all(map(_is_num, v)),
        "logits": lambda v: (
            isinstance(v, list) and all(isinstance(r, list) and all(map(_is_num, r)) for r in v)
        ),
        "step": lambda v: _is_int(v) and v >= 0,
        "opt": lambda v: v is None or isinstance(v, list),
    }
    optional = {"mean", "std", "logits", "step", "opt"}
    for key, ok in checks.items():
        if key not in state:
            if key in optional:
                continue
            return f"missing key {key!r}"
        if not ok(state[key]):
            return f"key {key!r} has a wrong type or value: {str(state[key])[:60]!r}"
    n = len(state["score"])
    if not len(state["unit"]) == len(state["counts"]) == len(state["rounds"]) == n:
        return "'unit', 'score', 'counts' and 'rounds' differ in length"
    if len({len(r) for r in state["unit"]}) > 1:
        return "the rows of 'unit' differ in length"
    return None


def _record(state, unit, scores, counts):
    state["unit"] += np.asarray(unit).tolist()
    state["score"] += np.asarray(scores, float).tolist()
    state["counts"] += np.asarray(counts, int).tolist()
    state["rounds"] += [state["round"]] * len(scores)


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """How much a searcher may spend, and its own knobs.

    ``candidates``: hard evaluations for ``random``/``lhs``/``grid``/``cem`` (``population``
    per ``cem`` round); ``grad`` runs ``steps`` Adam steps (``learning_rate``) from ``starts``
    starts, annealing the smooth detector from ``temperatures[0]`` to ``[1]`` and scoring
    the hard detector every ``eval_every`` steps. ``seed`` seeds every searcher.
    """

    candidates: int = 256
    seed: int = 0
    starts: int = 8
    steps: int = 100
    learning_rate: float = 0.1
    temperatures: tuple[float, float] = (1.0, 0.05)
    eval_every: int = 10
    population: int = 32


class _Round:
    """Book-keeping at the end of each round: time, checkpoint, progress."""

    def __init__(self, state, checkpoint, progress):
        self.state, self.checkpoint, self.progress = state, checkpoint, progress
        self.t_start = time.perf_counter() - state["seconds"]

    def finish(self, total_rounds):
        state = self.state
        state["round"] += 1
        state["seconds"] = time.perf_counter() - self.t_start
        state["evaluations"] = len(state["score"])
        if self.checkpoint is not None:
            self.checkpoint(state)
        if self.progress is not None:
            self.progress(state["round"], total_rounds, state["seconds"])


def search(
    evaluator: Evaluator,
    method: str = "lhs",
    settings: SearchSettings | None = None,
    *,
    state: dict | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> SearchResult:
    """Run (or resume, from ``state``) one searcher and return its best setting.

    ``settings`` (:class:`SearchSettings`) sets the budget; ``checkpoint(state)`` is called
    after every round with a JSON-able state that ``state=`` resumes from; ``progress(round,
    rounds, seconds)`` reports each round.
    """
    if method not in METHODS:
        raise ValueError(f"unknown search method {method!r}; expected one of {METHODS}")
    settings = SearchSettings() if settings is None else settings
    seed = settings.seed
    if state is None:
        state = _new_state(method, seed)
    elif state.get("method") != method or state.get("seed") != seed:
        raise ValueError(
            f"cannot resume: the checkpoint is of method {state.get('method')!r}, seed "
            f"{state.get('seed')!r}, not {method!r}, {seed!r}"
        )
    rounds = _Round(state, checkpoint, progress)
    runner = {"random": _sampled, "lhs": _sampled, "grid": _sampled, "cem": _cem, "grad": _grad}
    runner[method](evaluator, method, settings, state, rounds)
    state["done"] = True
    return result_of(state, evaluator.space)


def _sampled(evaluator, method, settings, state, rounds):
    """``random``, ``lhs``, ``grid``: a fixed set of points (the default first), in chunks."""
    space, candidates = evaluator.space, settings.candidates
    key = jax.random.key(settings.seed)
    if method == "grid":
        cand = space_mod.grid_points(candidates, space.dim)
    elif method == "lhs":
        cand = space_mod.latin_hypercube(key, max(candidates - 1, 1), space.dim)
    else:
        cand = space_mod.random_points(key, max(candidates - 1, 1), space.dim)
    cand = np.concatenate([space.unit_of(evaluator.base)[None, :], cand])
    size = max(evaluator.chunk, 64)
    total = math.ceil(cand.shape[0] / size)
    while state["round"] < total:
        part = cand[state["round"] * size : (state["round"] + 1) * size]
        s, c = evaluator.scores(part)
        _record(state, part, s, c)
        rounds.finish(total)


def _cem(evaluator, method, settings, state, rounds):
    """Cross-entropy method: a Gaussian in the unit cube, refitted to the best fifth."""
    space = evaluator.space
    base_unit = space.unit_of(evaluator.base)
    key = jax.random.key(settings.seed)
    pop = max(4, settings.population)
    total = max(1, math.ceil(settings.candidates / pop))
    n_elite = max(2, pop // 5)
    if "mean" not in state:
        state["mean"] = base_unit.tolist()
        state["std"] = [0.3] * space.dim
    while state["round"] < total:
        k = jax.random.fold_in(key, state["round"])
        mean, std = np.asarray(state["mean"]), np.asarray(state["std"])
        pts = mean + std * np.asarray(jax.random.normal(k, (pop, space.dim), jnp.float64))
        pts = np.clip(pts, 0.0, 1.0)
        if state["round"] == 0:
            pts[0] = base_unit
        s, c = evaluator.scores(pts)
        _record(state, pts, s, c)
        elite = pts[np.argsort(-s, kind="stable")[:n_elite]]
        state["mean"] = (0.3 * mean + 0.7 * elite.mean(0)).tolist()
        state["std"] = np.maximum(0.3 * std + 0.7 * elite.std(0), 0.02).tolist()
        rounds.finish(total)


def _grad_start(evaluator, settings, state, opt):
    """The logits and optimiser state to start (or resume) gradient ascent from."""
    space = evaluator.space
    if "logits" not in state:
        starts, eps = settings.starts, 1e-3
        starts_unit = np.concatenate(
            [
                space.unit_of(evaluator.base)[None, :],
                space_mod.latin_hypercube(
                    jax.random.key(settings.seed), max(starts - 1, 1), space.dim
                ),
            ]
        )[:starts]
        u = np.clip(starts_unit, eps, 1 - eps)
        state["logits"] = np.log(u / (1 - u)).tolist()
        state["step"] = 0
        state["opt"] = None
    logits = jnp.asarray(state["logits"])
    opt_state = opt.init(logits)
    if state["opt"] is not None:
        leaves, tree = jax.tree.flatten(opt_state)
        opt_state = jax.tree.unflatten(
            tree,
            [jnp.asarray(a, leaf.dtype) for a, leaf in zip(state["opt"], leaves, strict=True)],
        )
    return logits, opt_state


def _grad(evaluator, method, settings, state, rounds):
    """Adam ascent on the smooth objective (annealed temperature) from several starts."""
    opt = optax.adam(settings.learning_rate)
    logits, opt_state = _grad_start(evaluator, settings, state, opt)
    steps, eval_every = settings.steps, settings.eval_every
    total = math.ceil(steps / eval_every)
    t0, t1 = settings.temperatures
    if state["step"] == 0:
        s, c = evaluator.scores(np.asarray(jax.nn.sigmoid(logits)))
        _record(state, np.asarray(jax.nn.sigmoid(logits)), s, c)
    while state["step"] < steps:
        for _ in range(min(eval_every, steps - state["step"])):
            frac = state["step"] / max(steps - 1, 1)
            temp = t0 * (t1 / t0) ** frac
            _, g = evaluator.smooth(np.asarray(logits), temp)
            state["gradient_evaluations"] += logits.shape[0]
            # ascent: optax minimizes, so feed the negated gradient
            updates, opt_state = opt.update(-jnp.asarray(g), opt_state, logits)
            logits = optax.apply_updates(logits, updates)
            logits = jnp.where(jnp.isfinite(logits), logits, 0.0)
            state["step"] += 1
        unit = np.asarray(jax.nn.sigmoid(logits))
        s, c = evaluator.scores(unit)
        _record(state, unit, s, c)
        state["logits"] = np.asarray(logits).tolist()
        state["opt"] = [np.asarray(a).tolist() for a in jax.tree.leaves(opt_state)]
        rounds.finish(total)


def result_of(state: dict, space: SearchSpace) -> SearchResult:
    """The :class:`SearchResult` of a (finished or checkpointed) search state."""
    unit = np.asarray(state["unit"], float).reshape(-1, space.dim)
    score = np.asarray(state["score"], float)
    counts = np.asarray(state["counts"], int).reshape(-1, 3)
    i = int(np.argmax(score))  # first of the best: the default setting wins ties
    return SearchResult(
        method=state["method"],
        best=space.as_dict(unit[i]),
        best_unit=unit[i],
        score=float(score[i]),
        counts=tuple(int(x) for x in counts[i]),
        history={
            "unit": unit,
            "score": score,
            "round": np.asarray(state["rounds"], int),
            "best_so_far": np.maximum.accumulate(score),
        },
        evaluations=len(score),
        gradient_evaluations=int(state["gradient_evaluations"]),
        seconds=float(state["seconds"]),
    )
