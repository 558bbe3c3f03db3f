"""The joint search: filter settings (noise sigmas, gate probabilities, tentative window, bias
noise) searched with the detector thresholds, for loop-detection quality.

A filter setting changes the estimate, so each one costs a filter pass per mission; the
thresholds do not, so every threshold candidate is scored on the detection tables of those
passes (:class:`tuning.problem.LoopProblem`), never by filtering again:

- :func:`simulate` draws B missions once (:class:`Missions`: their inputs, truth, true loop
  events and dead-reckoning ATE with the base config);
- :func:`evaluate` filters K settings x B missions in batched calls (``K * B`` missions
  flattened, each with its own :class:`jaxslam.ekf.FilterParams`, in chunks sized to
  memory; one compiled program per capacity rung whatever K and the values);
- :func:`search` proposes K filter settings a round (Latin hypercube, random or the
  cross-entropy method in :class:`tuning.space.FilterSpace`, the base config first; or one a
  round by Adam on the smooth objective, differentiated through the filter with the
  associations held fixed, :mod:`tuning.gradient`), and for
  each runs the threshold searcher of :func:`tuning.search.search` on its tables
  (``search="all"``) or scores the base thresholds (``"filter"``). A setting's score is its
  best loop objective minus ``ate_weight`` times its mean ATE over dead reckoning; a setting
  whose mean ATE exceeds ``max_ate_ratio`` times the base setting's is infeasible (ranked
  below every feasible one). The state after every round is plain JSON, and a search resumed
  from it gives the result of an uninterrupted one.

With an empty filter space the joint search is the threshold search of
:func:`tuning.search.search` on the base config's tables, exactly.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxslam import memory, pipeline, runner, sim
from jaxslam.config import Config
from jaxslam.contracts import StepInputs
from jaxslam.ekf import FilterParams, init_belief, no_sonar
from tuning import gradient as gradient_mod
from tuning import noise as noise_mod
from tuning import problem as problem_mod
from tuning import search as search_mod
from tuning import space as space_mod
from tuning.objectives import Objective
from tuning.space import FilterSpace, SearchSpace

SEARCHES = ("thresholds", "filter", "all")
FILTER_METHODS = ("lhs", "random", "cem", "grad")
INFEASIBLE = -3.0  # below every objective's range: feasible settings always rank first


class Missions(NamedTuple):
    """B missions (simulated or logged), drawn once and filtered with every candidate setting:
    one padded batch of filter inputs with their initial states, truth and loop events."""

    inputs: StepInputs  # (B, T, ...) host arrays; logs padded with no-op steps
    pose0: np.ndarray  # (B, 5) initial state
    std0: np.ndarray  # (B, 5) its standard deviations
    true_xy: np.ndarray  # (B, T, 2) true position at the end of each step, NaN where unknown
    events: list  # per mission: (E, 2) true loop events [s] in the filter's time
    dr_ate: np.ndarray  # (B,) dead-reckoning ATE [m] with the base config (NaN: no truth)
    names: list  # per mission

    @property
    def count(self) -> int:
        """The number of missions B."""
        return len(self.events)


def mission_ate(pose_xy, true_xy) -> np.ndarray:
    """RMS position error over the steps of each mission whose truth is known (unaligned, as
    the Monte-Carlo driver scores it): ``(..., T, 2)`` -> ``(...)``; NaN without truth."""
    true_xy = np.asarray(true_xy, np.float64)
    d = np.asarray(pose_xy, np.float64) - true_xy
    sq = np.sum(d * d, axis=-1)  # NaN where the estimate is (a diverged run stays NaN)
    known = np.all(np.isfinite(true_xy), axis=-1)
    n = np.sum(known, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(np.sum(np.where(known, sq, 0.0), axis=-1) / n), np.nan)


def _dead_reckoning_ate(inputs, pose0, std0, true_xy, cfg: Config) -> np.ndarray:
    dtype = cfg.dtype
    params, options = cfg.filter_params(dtype), cfg.options().dead_reckoning()
    model = dict(model=options.model, noise=params.noise)
    dr0 = jax.vmap(lambda p, s: init_belief(p, s, 1, dtype=dtype, **model))(
        jnp.asarray(pose0, dtype), jnp.asarray(std0, dtype)
    )
    _, dr = runner.run_batch(params, dr0, no_sonar(inputs, keep_slots=False), options, "vmap")
    return mission_ate(np.asarray(dr.pose)[..., :2], true_xy)


def simulate(scenario: str, cfg: Config, *, missions: int, seed: int) -> Missions:
    """``missions`` missions of ``scenario`` (mission i: ``fold_in(key(seed), i)``, as
    :func:`tuning.problem.simulate` draws them), their loop truth and dead-reckoning ATE."""
    batch = sim.simulate_batch(pipeline.mission_keys(seed, np.arange(missions)), scenario, cfg.sim)
    batch = jax.tree.map(np.asarray, batch)
    events = [
        sim.mission_loop_truth(jax.tree.map(lambda a, b=b: a[b], batch), cfg.sim).events
        for b in range(missions)
    ]
    pose0 = np.asarray(batch.initial_pose, np.float64)
    std0 = np.tile(np.asarray(cfg.filter.initial_std, np.float64), (missions, 1))
    true_xy = np.asarray(batch.true_pose[..., :2], np.float64)
    dr = _dead_reckoning_ate(batch.inputs, pose0, std0, true_xy, cfg)
    names = [f"{scenario}_seed{seed}_{i}" for i in range(missions)]
    return Missions(batch.inputs, pose0, std0, true_xy, events, dr, names)


def from_logs(logs: list, cfg: Config) -> Missions:
    """Mission logs (:class:`jaxslam.logs.MissionLog`) that carry their true loop events
    (``loops_gt.csv``) as missions: gridded on the config's grid, padded to one batch, from
    the initial state ``jaxslam run`` uses, the truth (``groundtruth.csv``, where given)
    interpolated at the grid times. ValueError naming a log without loop truth."""
    from jaxslam import grid, metrics

    f = cfg.filter
    gridded = [grid.grid_log(log, dt=f.dt, m_max=f.m_max) for log in logs]
    steps = max(inp.dt.shape[0] for inp, _ in gridded)
    m = max(inp.sonar_valid.shape[1] for inp, _ in gridded)
    padded, true_xy, events = [], [], []
    for log, (inp, info) in zip(logs, gridded, strict=True):
        if log.loops_gt is None:
            raise ValueError(f"{log.name}: has no loops_gt.csv (tuning needs true loop events)")
        padded.append(grid.pad_inputs(inp, steps, m))
        t_filter = np.cumsum(np.asarray(inp.dt, np.float64))
        offset = float(info.t[0]) - float(t_filter[0]) if len(t_filter) else 0.0
        gt = log.loops_gt
        events.append(np.stack([gt["start"], gt["end"]], axis=1).reshape(-1, 2) - offset)
        xy = np.full((steps, 2), np.nan)
        if log.groundtruth is not None and len(info.t):
            pose, inside = metrics.interpolate_truth(log.groundtruth, np.asarray(info.t, float))
            xy[: len(info.t)] = np.where(inside[:, None], pose[:, :2], np.nan)
        true_xy.append(xy)
    inputs = jax.tree.map(lambda *a: np.stack(a), *padded)
    states = [pipeline.initial_state(log, cfg) for log in logs]
    pose0 = np.stack([np.asarray(s[0], np.float64) for s in states])
    std0 = np.stack([np.asarray(s[1], np.float64) for s in states])
    true_xy = np.stack(true_xy)
    dr = _dead_reckoning_ate(inputs, pose0, std0, true_xy, cfg)
    return Missions(inputs, pose0, std0, true_xy, events, dr, [log.name for log in logs])


class Evaluation(NamedTuple):
    """K filter settings over B missions."""

    problems: list  # K LoopProblems (B missions each)
    ate: np.ndarray  # (K, B) [m]
    seconds: float
    labels: list | None = None  # with keep_labels: K arrays (B, T, M) of return labels


def evaluate(
    ms: Missions,
    params: FilterParams,
    cfg: Config,
    *,
    n_max: int,
    memory_gb: float = 1.0,
    progress: Callable[[int, int, float], None] | None = None,
    keep_labels: bool = False,
) -> Evaluation:
    """Filter every mission of ``ms`` with every setting of ``params`` (a leading K axis): the
    ``K * B`` runs flattened (setting-major) into batched calls of at most ``memory_gb`` of
    outputs, each run with its own parameters (``runner.run_segments(...,
    per_mission_params=True)``, capacity following the maps up to ``n_max``). With
    ``keep_labels`` the landmark label of every return (:func:`tuning.noise.labels_from`) is
    kept too, for the gradient (:mod:`tuning.gradient`)."""
    t0 = time.perf_counter()
    k = int(jnp.shape(params.gate_prob)[0])
    b = ms.count
    dtype = cfg.dtype
    options = cfg.options()
    inputs = ms.inputs
    steps = int(inputs.dt.shape[1])
    m_max = int(inputs.sonar_valid.shape[-1])
    per = memory.run_bytes(1, steps, m_max, n_max, cfg.filter.itemsize)
    chunk = max(1, min(k * b, int(memory_gb * 2**30 // per)))
    flat_k = np.repeat(np.arange(k), b)
    flat_b = np.tile(np.arange(b), k)
    tables, ate, labels = [], np.zeros(k * b), []
    segment = runner.segment_length(steps)
    for lo in range(0, k * b, chunk):
        ks, bs = flat_k[lo : lo + chunk], flat_b[lo : lo + chunk]
        p = jax.tree.map(lambda a, ks=ks: jnp.asarray(a)[ks], params)
        pose0 = jnp.asarray(ms.pose0[bs], dtype)
        std0 = jnp.asarray(ms.std0[bs], dtype)
        b0 = jax.vmap(
            lambda pose, s0, noise: init_belief(
                pose, s0, n_max, dtype=dtype, model=options.model, noise=noise
            )
        )(pose0, std0, p.noise)
        inp = jax.tree.map(lambda a, bs=bs: jnp.asarray(a[bs]), inputs)
        ticks = None
        if progress is not None:
            ticks = _Ticks(progress, lo, len(bs), steps, k * b, t0)
        _, out = runner.run_segments(
            p, b0, inp, options, "auto", segment, ticks, per_mission_params=True
        )
        part = problem_mod.from_outputs(
            out,
            [ms.events[i] for i in bs],
            n_max=n_max,
            options=options,
            anchor_spacing=cfg.detector.anchor_spacing,
            tol=cfg.detector.tol,
        )
        tables.append(part.tables)
        if keep_labels:
            labels.append(
                noise_mod.labels_from(np.asarray(out.assoc_kind), np.asarray(out.assoc_uid))
            )
        ate[lo : lo + len(bs)] = mission_ate(np.asarray(out.pose)[..., :2], ms.true_xy[bs])
        if progress is not None:
            progress(lo + len(bs), k * b, time.perf_counter() - t0)
    every = problem_mod.pad_tables(tables)
    ev, valid = problem_mod.pad_events(ms.events)
    tol = np.asarray(cfg.detector.tol, np.float64)
    problems = [
        problem_mod.LoopProblem(
            jax.tree.map(lambda a, i=i: a[i * b : (i + 1) * b], every), ev, valid, tol
        )
        for i in range(k)
    ]
    kept = None
    if keep_labels:
        flat = np.concatenate(labels)
        kept = [flat[i * b : (i + 1) * b] for i in range(k)]
    return Evaluation(problems, ate.reshape(k, b), time.perf_counter() - t0, kept)


class _Ticks:
    """What :func:`jaxslam.runner.run_segments` tells a progress bar (steps of one batched
    call), turned into filter passes of the whole evaluation for ``callback``."""

    def __init__(self, callback, offset, runs, steps, total, t0):
        self.callback, self.offset, self.runs = callback, offset, runs
        self.steps, self.total, self.t0 = steps, total, t0

    def open(self):
        return self

    def phase(self, text):
        pass

    def start(self):
        pass

    def update(self, done_steps):
        frac = min(1.0, done_steps / max(self.steps, 1))
        self.callback(self.offset + self.runs * frac, self.total, time.perf_counter() - self.t0)


@dataclasses.dataclass(frozen=True)
class JointSettings:
    """What the joint search spends and how it ranks settings.

    ``search``: ``"all"`` (thresholds searched on every filter setting's tables) or
    ``"filter"`` (the base thresholds only); ``method``: ``lhs``, ``random``, ``cem`` over
    the filter space, or ``grad`` (Adam from the base config on the smooth objective, its
    gradient through the filter, ``learning_rate`` in the unit box, ``temperature`` of the
    smooth detector; one setting a round); ``candidates``: filter settings scored in all,
    ``per_round`` a round (one batched call; ``cem``'s population); ``thresholds``: the
    inner threshold searcher's method and budget (:class:`tuning.search.SearchSettings`);
    ``ate_weight``: lambda of ``objective - lambda * mean(ATE / DR)``; ``max_ate_ratio``: a
    setting whose mean ATE exceeds this times the base setting's is infeasible (``inf``: no
    limit); ``memory_gb``: filter outputs held per batched call (:func:`evaluate`)."""

    search: str = "all"
    method: str = "lhs"
    candidates: int = 16
    per_round: int = 8
    seed: int = 0
    threshold_method: str = "lhs"
    thresholds: search_mod.SearchSettings = search_mod.SearchSettings()
    ate_weight: float = 0.0
    max_ate_ratio: float = 1.05
    memory_gb: float = 1.0  # outputs held per batched filter call
    learning_rate: float = 0.05  # grad: Adam step in the unit box
    temperature: float = 0.5  # grad: the smooth detector's

    def __post_init__(self):
        if self.search not in ("filter", "all"):
            raise ValueError(f"joint search must be 'filter' or 'all', got {self.search!r}")
        if self.method not in FILTER_METHODS:
            raise ValueError(f"unknown filter search method {self.method!r}: {FILTER_METHODS}")
        if self.candidates < 1 or self.per_round < 1:
            raise ValueError("candidates and per_round must be at least 1")
        if not (self.ate_weight >= 0 and self.max_ate_ratio > 0):
            raise ValueError("ate_weight must be >= 0 and max_ate_ratio positive")


class JointResult(NamedTuple):
    """The best filter setting found, its thresholds, and every setting scored."""

    best: int  # index of the best setting in ``settings``
    unit: np.ndarray  # (K, D) filter unit points scored
    score: np.ndarray  # (K,) ranked value (objective - weight * ATE/DR, or infeasible)
    objective: np.ndarray  # (K,) the loop objective of each setting's best thresholds
    ate: np.ndarray  # (K, B) [m]
    threshold_unit: np.ndarray  # (K, D_t) the best thresholds of each setting
    counts: np.ndarray  # (K, 3) their (tp, fp, fn)
    rounds: np.ndarray  # (K,)
    threshold_evaluations: int  # threshold settings scored in all
    filter_passes: int  # mission filter passes in all
    seconds: float
    gradient_evaluations: int = 0  # grad: gradients through the filter (each over B missions)


def _candidates(space: FilterSpace, settings: JointSettings) -> np.ndarray:
    key = jax.random.key(settings.seed)
    n = max(settings.candidates - 1, 1)
    if settings.method == "lhs":
        pts = space_mod.latin_hypercube(key, n, max(space.dim, 1))[:, : space.dim]
    else:
        pts = space_mod.random_points(key, n, max(space.dim, 1))[:, : space.dim]
    pts = np.concatenate([space.base_unit()[None, :], pts])
    return pts[: settings.candidates] if space.dim else pts[:1]


def _inner(problem, tspace, objective, base_det, settings: JointSettings):
    """The best thresholds on one filter setting's tables: (objective, unit, counts, evals)."""
    evaluator = search_mod.Evaluator(problem, tspace, objective, base_det)
    if settings.search == "filter":
        unit = tspace.unit_of(evaluator.base)[None, :]
        s, c = evaluator.scores(unit)
        return float(s[0]), unit[0], c[0], 1, None
    result = search_mod.search(evaluator, settings.threshold_method, settings.thresholds)
    return result.score, result.best_unit, np.asarray(result.counts), result.evaluations, result


def _rank(objective: float, ate: np.ndarray, dr: np.ndarray, ate0: float | None, s) -> float:
    if ate0 is None or not np.isfinite(ate0):  # no truth to score the track: loops only
        return objective
    ratio = float(np.mean(ate)) / ate0 if ate0 > 0 else 1.0
    if not np.isfinite(ratio) or ratio > s.max_ate_ratio:
        return INFEASIBLE - (ratio - s.max_ate_ratio if np.isfinite(ratio) else 1e6)
    return objective - s.ate_weight * float(np.mean(ate / np.maximum(dr, 1e-12)))


def new_state(settings: JointSettings) -> dict[str, Any]:
    """A fresh joint-search state (plain JSON)."""
    return {
        "kind": "joint",
        "search": settings.search,
        "method": settings.method,
        "seed": settings.seed,
        "round": 0,
        "done": False,
        "unit": [],
        "score": [],
        "objective": [],
        "ate": [],
        "threshold_unit": [],
        "counts": [],
        "rounds": [],
        "threshold_evaluations": 0,
        "seconds": 0.0,
    }


def check_state(state, settings: JointSettings) -> str | None:
    """What is wrong with a saved joint ``state`` for resuming with ``settings``, or None."""
    if not isinstance(state, dict) or state.get("kind") != "joint":
        return "not a joint-search state"
    for key in ("search", "method", "seed"):
        if state.get(key) != getattr(settings, key):
            return f"the saved search has {key} {state.get(key)!r}, not {getattr(settings, key)!r}"
    lists = ("unit", "score", "objective", "ate", "threshold_unit", "counts", "rounds")
    for key in (*lists, "round", "threshold_evaluations", "seconds"):
        if key not in state:
            return f"missing key {key!r}"
    if any(not isinstance(state[k], list) for k in lists):
        return "a per-setting entry is not a list"
    if len({len(state[k]) for k in lists}) != 1:
        return "the per-setting lists differ in length"
    try:
        np.asarray(state["unit"], float), np.asarray(state["ate"], float)
        np.asarray(state["counts"], int)
    except (TypeError, ValueError):
        return "a per-setting entry is not numeric"
    if not (isinstance(state["round"], int) and state["round"] >= 0):
        return "'round' must be a non-negative integer"
    return None


def search(
    ms: Missions,
    cfg: Config,
    space: FilterSpace,
    objective: Objective,
    settings: JointSettings | None = None,
    *,
    n_max: int,
    tspace: SearchSpace | None = None,
    state: dict | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> JointResult:
    """Run (or resume from ``state``) the joint search on the missions ``ms``;
    ``checkpoint(state)`` after every round, ``progress(filter passes done, passes in all,
    seconds)`` after every batched call."""
    settings = JointSettings() if settings is None else settings
    tspace = SearchSpace() if tspace is None else tspace
    state = new_state(settings) if state is None else state
    why = check_state(state, settings)
    if why:
        raise ValueError(f"cannot resume: {why}")
    base_params = cfg.filter_params(cfg.dtype)
    base_det = cfg.detector_params(cfg.dtype)
    t_start = time.perf_counter() - state["seconds"]
    fixed = _candidates(space, settings)
    method = settings.method
    total, per_round = _budget(space, settings, fixed)
    sampled = method in ("lhs", "random")
    passes = (fixed.shape[0] if sampled else total * per_round) * ms.count
    while state["round"] < total:
        r = state["round"]
        units = _propose(state, space, settings, fixed, r)

        done0 = len(state["score"]) * ms.count

        def tick(done, n, sec, done0=done0):
            if progress is not None:
                progress(done0 + done, passes, time.perf_counter() - t_start)

        ev = evaluate(
            ms,
            space.params(units, base_params),
            cfg,
            n_max=n_max,
            memory_gb=settings.memory_gb,
            progress=tick,
            keep_labels=method == "grad",
        )
        ate0 = float(np.mean(state["ate"][0])) if state["ate"] else float(np.mean(ev.ate[0]))
        for i in range(units.shape[0]):
            obj, tu, counts, n_eval, _ = _inner(
                ev.problems[i], tspace, objective, base_det, settings
            )
            state["unit"].append(np.asarray(units[i], float).tolist())
            state["objective"].append(float(obj))
            state["ate"].append(ev.ate[i].tolist())
            state["score"].append(_rank(obj, ev.ate[i], ms.dr_ate, ate0, settings))
            state["threshold_unit"].append(np.asarray(tu, float).tolist())
            state["counts"].append(np.asarray(counts, int).tolist())
            state["rounds"].append(r)
            state["threshold_evaluations"] += int(n_eval)
        if method == "cem":
            _cem_refit(state, settings, r)
        elif method == "grad" and r + 1 < total:
            _grad_step(
                state, space, settings, (ms, cfg, ev.labels[0]), (tspace, base_det, objective)
            )
        state["round"] += 1
        state["seconds"] = time.perf_counter() - t_start
        if checkpoint is not None:
            checkpoint(state)
    state["done"] = True
    return result_of(state, ms.count)


def _budget(space: FilterSpace, settings: JointSettings, fixed) -> tuple[int, int]:
    """Rounds, and settings per round."""
    if settings.method == "cem":
        return (
            max(1, math.ceil(settings.candidates / settings.per_round)) if space.dim else 1,
            settings.per_round,
        )
    if settings.method == "grad":  # one setting a round: the iterate
        return (settings.candidates if space.dim else 1), 1
    return math.ceil(fixed.shape[0] / settings.per_round), settings.per_round


def _propose(state, space: FilterSpace, settings: JointSettings, fixed, r: int) -> np.ndarray:
    """The unit points of round ``r``."""
    if settings.method == "cem":
        return _cem_round(state, space, settings, r)
    if settings.method == "grad":
        return np.asarray(state.setdefault("current", space.base_unit().tolist()))[None, :]
    return fixed[r * settings.per_round : (r + 1) * settings.per_round]


def _grad_step(state, space: FilterSpace, settings: JointSettings, data, scoring) -> None:
    """One Adam (optax) ascent step of the iterate on the smooth detector's objective, its
    gradient through the filter with the associations of the iterate's own pass held fixed
    (:mod:`tuning.gradient`) and the thresholds the inner search found for it; the sigmas move,
    the probabilities and the window keep their values."""
    ms, cfg, labels = data
    tspace, base_det, objective = scoring
    unit = np.asarray(state["current"], float)
    names = tuple(n for n in space.names if space_mod._kind(n) == "log")
    idx = [space.names.index(n) for n in names]
    gu = np.zeros(space.dim)
    if names:
        params = jax.tree.map(
            lambda a: a[0], space.params(unit[None, :], cfg.filter_params(cfg.dtype))
        )
        labelled = gradient_mod.label(ms, labels, cfg)
        st = gradient_mod.statics(names, cfg, labelled, objective)
        t_unit = np.asarray(state["threshold_unit"][-1], float)[None, :]
        det = jax.tree.map(lambda a: a[0], tspace.settings(jnp.asarray(t_unit), base_det))
        _, g = gradient_mod.value_and_grad(
            jnp.zeros(len(names), cfg.dtype),
            params,
            det,
            gradient_mod.arrays(labelled),
            settings.temperature,
            st,
        )
        # d objective / d unit = 2 span d objective / d log sigma (delta = span (2u - 1))
        gu[idx] = 2.0 * np.asarray(space.spans)[idx] * np.where(np.isfinite(g), g, 0.0)
    opt = optax.adam(settings.learning_rate)
    u = jnp.asarray(unit)
    opt_state = opt.init(u)
    if state.get("opt") is not None:
        leaves, tree = jax.tree.flatten(opt_state)
        opt_state = jax.tree.unflatten(
            tree, [jnp.asarray(a, x.dtype) for a, x in zip(state["opt"], leaves, strict=True)]
        )
    updates, opt_state = opt.update(-jnp.asarray(gu), opt_state, u)  # ascent
    state["current"] = np.clip(np.asarray(optax.apply_updates(u, updates)), 0.0, 1.0).tolist()
    state["opt"] = [np.asarray(a).tolist() for a in jax.tree.leaves(opt_state)]
    state["gradient"] = gu.tolist()
    state["gradient_evaluations"] = state.get("gradient_evaluations", 0) + 1


def _cem_round(state, space: FilterSpace, settings: JointSettings, r: int) -> np.ndarray:
    if "mean" not in state:
        state["mean"] = space.base_unit().tolist()
        state["std"] = [0.2] * space.dim
    key = jax.random.fold_in(jax.random.key(settings.seed), r)
    mean, std = np.asarray(state["mean"]), np.asarray(state["std"])
    noise = np.asarray(jax.random.normal(key, (settings.per_round, space.dim), jnp.float64))
    pts = np.clip(mean + std * noise, 0.0, 1.0)
    if r == 0:
        pts[0] = space.base_unit()
    return pts


def _cem_refit(state, settings: JointSettings, r: int) -> None:
    rows = [i for i, rr in enumerate(state["rounds"]) if rr == r]
    pts = np.asarray([state["unit"][i] for i in rows])
    score = np.asarray([state["score"][i] for i in rows])
    n_elite = max(2, len(rows) // 4)
    elite = pts[np.argsort(-score, kind="stable")[:n_elite]]
    mean, std = np.asarray(state["mean"]), np.asarray(state["std"])
    state["mean"] = (0.3 * mean + 0.7 * elite.mean(0)).tolist()
    state["std"] = np.maximum(0.3 * std + 0.7 * elite.std(0), 0.02).tolist()


def result_of(state: dict, missions: int) -> JointResult:
    """The :class:`JointResult` of a (finished or checkpointed) joint-search state."""
    score = np.asarray(state["score"], float)
    n = len(score)
    return JointResult(
        best=int(np.argmax(score)),  # the first of the best: the base setting wins ties
        unit=np.asarray(state["unit"], float).reshape(n, -1),
        score=score,
        objective=np.asarray(state["objective"], float),
        ate=np.asarray(state["ate"], float).reshape(n, missions),
        threshold_unit=np.asarray(state["threshold_unit"], float).reshape(n, -1),
        counts=np.asarray(state["counts"], int).reshape(n, 3),
        rounds=np.asarray(state["rounds"], int),
        threshold_evaluations=int(state["threshold_evaluations"]),
        filter_passes=n * missions,
        seconds=float(state["seconds"]),
        gradient_evaluations=int(state.get("gradient_evaluations", 0)),
    )
