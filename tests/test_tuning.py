"""The tuner (tuning/): objectives against their formulas, the vectorized evaluator against
the scan detector run setting by setting, compile-once for any number of candidates, the
searchers (best is the argmax of what they scored; never worse than the default; resume
equals an uninterrupted run)."""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import config as config_mod
from jaxslam import loop_closure as lc
from tests.test_loop_closure import _inputs, random_timeline
from tuning import problem as problem_mod
from tuning import search as search_mod
from tuning import space as space_mod
from tuning.objectives import Objective
from tuning.space import SearchSpace

N_MAX = 12


@pytest.fixture(scope="module")
def synthetic():
    """Six two-lap timelines with one true loop event each (the second lap's start)."""
    tls = [random_timeline(s, steps=400) for s in range(6)]
    inputs = jax.tree.map(lambda *a: jnp.stack(a), *[_inputs(t) for t in tls])
    events = [np.array([[t["t"][200], t["t"][260]]]) for t in tls]
    cap = lc.table_capacity(inputs)
    tables = jax.vmap(partial(lc.build_table, capacity=cap, n_max=N_MAX, anchor="nearest"))(inputs)
    ev, valid = problem_mod.pad_events(events)
    prob = problem_mod.LoopProblem(jax.tree.map(np.asarray, tables), ev, valid, np.asarray(15.0))
    return tls, inputs, events, prob


BASE = lc.DetectorParams(
    dt1=jnp.asarray(20.0),
    dt2=jnp.asarray(60.0),
    dt3=jnp.asarray(100.0),
    dist=jnp.asarray(5.0),
    dist_fraction=jnp.asarray(0.0),
    anchor_spacing=jnp.asarray(5.0),
    rules=jnp.ones(5, bool),
)


@pytest.mark.parametrize("seed", range(5))
def test_objectives_match_their_formulas(seed):
    rng = np.random.default_rng(seed)
    tp, fp, fn = (rng.integers(0, 20, 50).astype(float) for _ in range(3))
    tp[:3], fp[:3], fn[:3] = [0, 0, 5], [0, 3, 0], [0, 0, 0]
    det, ev = tp + fp, tp + fn
    prec = np.where(det > 0, tp / np.maximum(det, 1), 1.0)
    rec = np.where(ev > 0, tp / np.maximum(ev, 1), 1.0)
    f1 = np.where(det + ev > 0, 2 * tp / np.maximum(det + ev, 1), 1.0)
    np.testing.assert_allclose(Objective("f1").hard(tp, fp, fn), f1)
    b = 2.0
    fb = np.where(b * b * ev + det > 0, (1 + b * b) * tp / np.maximum(b * b * ev + det, 1), 1.0)
    np.testing.assert_allclose(Objective("fbeta", beta=b).hard(tp, fp, fn), fb)
    rp = np.where(prec >= 0.8, rec, prec - 0.8 - 1)
    np.testing.assert_allclose(
        Objective("recall_at_precision", min_precision=0.8).hard(tp, fp, fn), rp
    )
    with pytest.raises(ValueError, match="unknown objective"):
        Objective("accuracy")


def test_latin_hypercube_and_grid():
    pts = space_mod.latin_hypercube(jax.random.key(3), 40, 5)
    assert pts.shape == (40, 5)
    for d in range(5):  # one point in each of the 40 slices of every axis
        np.testing.assert_array_equal(np.sort(np.floor(pts[:, d] * 40)), np.arange(40))
    g = space_mod.grid_points(243, 5)
    assert g.shape == (243, 5) and len(np.unique(g, axis=0)) == 243
    space = SearchSpace()
    unit = space.unit_of(BASE)
    back = space.settings(jnp.asarray(unit)[None, :], BASE)
    for name in space.names:
        assert float(getattr(back, name)[0]) == pytest.approx(float(getattr(BASE, name)))
    with pytest.raises(ValueError, match="cannot search"):
        SearchSpace.of(names=("dt1", "gate"))


def _brute_counts(inputs, events, settings_list, anchor="nearest"):
    out = []
    for p in settings_list:
        c = np.zeros(3, int)
        for b in range(len(events)):
            inp = jax.tree.map(lambda a, b=b: a[b], inputs)
            d = lc.detect(p, inp, n_max=N_MAX, anchor=anchor).detected
            s = lc.score_events(d, inp.t, jnp.asarray(events[b]), tol=15.0)
            c += [int(s.tp), int(s.fp), int(s.fn)]
        out.append(c)
    return np.array(out)


def test_evaluator_equals_scan_detector_per_setting_and_compiles_once(synthetic):
    tls, inputs, events, prob = synthetic
    space = SearchSpace()
    ev = search_mod.Evaluator(prob, space, Objective(), BASE, chunk=4)
    unit = np.array(space_mod.latin_hypercube(jax.random.key(0), 7, space.dim))
    unit[0] = space.unit_of(BASE)
    counts = ev.counts(unit)
    settings = space.settings(jnp.asarray(unit), BASE)
    brute = _brute_counts(
        inputs, events, [jax.tree.map(lambda a, i=i: a[i], settings) for i in range(7)]
    )
    np.testing.assert_array_equal(counts, brute)
    size = search_mod._counts_chunk._cache_size()
    for k in (1, 3, 50):  # any number of candidates: the same compiled chunk
        ev.counts(space_mod.random_points(jax.random.key(k), k, space.dim))
    assert search_mod._counts_chunk._cache_size() == size


@pytest.mark.parametrize("method", ["random", "lhs", "grid", "cem", "grad"])
def test_search_best_is_argmax_of_scored_and_beats_default(synthetic, method):
    *_, prob = synthetic
    space = SearchSpace()
    ev = search_mod.Evaluator(prob, space, Objective(), BASE)
    settings = search_mod.SearchSettings(candidates=96, steps=20, starts=4, seed=2)
    res = search_mod.search(ev, method, settings)
    default = float(ev.scores(space.unit_of(BASE)[None, :])[0][0])
    h = res.history
    assert res.score == pytest.approx(h["score"].max()) and res.score >= default
    # the reported best really scores that (re-scored independently)
    again, counts = ev.scores(res.best_unit[None, :])
    assert float(again[0]) == pytest.approx(res.score) and tuple(counts[0]) == res.counts
    np.testing.assert_array_equal(h["best_so_far"], np.maximum.accumulate(h["score"]))
    assert np.all(np.diff(h["best_so_far"]) >= 0)
    if method == "grad":
        assert res.gradient_evaluations == 4 * 20


@pytest.mark.parametrize("method", ["lhs", "cem", "grad"])
def test_interrupted_search_resumes_to_the_same_result(synthetic, method):
    *_, prob = synthetic
    space = SearchSpace()
    settings = search_mod.SearchSettings(
        candidates=160, steps=20, starts=3, seed=5, eval_every=5, population=40
    )
    full = search_mod.search(search_mod.Evaluator(prob, space, Objective(), BASE), method, settings)
    saved = []

    class Stop(Exception):
        pass

    def checkpoint(state):
        import json

        saved.append(json.loads(json.dumps(state)))  # what a file would hold
        if len(saved) == 2:
            raise Stop

    with pytest.raises(Stop):
        search_mod.search(
            search_mod.Evaluator(prob, space, Objective(), BASE),
            method,
            settings,
            checkpoint=checkpoint,
        )
    resumed = search_mod.search(
        search_mod.Evaluator(prob, space, Objective(), BASE), method, settings, state=saved[-1]
    )
    np.testing.assert_allclose(resumed.history["score"], full.history["score"])
    np.testing.assert_allclose(resumed.best_unit, full.best_unit, rtol=1e-9)
    with pytest.raises(ValueError, match="cannot resume"):
        search_mod.search(
            search_mod.Evaluator(prob, space, Objective(), BASE),
            "random",
            settings,
            state=saved[-1],
        )


def test_pad_tables_keeps_detections(synthetic):
    tls, inputs, events, prob = synthetic
    a = jax.tree.map(lambda x: x[:3], prob.tables)
    b = jax.tree.map(lambda x: x[3:], prob.tables)
    short = jax.tree.map(lambda x: x[:, : x.shape[1] - 10] if x.ndim > 1 else x, b)
    short = short._replace(overflow=np.asarray(short.overflow))
    merged = problem_mod.pad_tables([a, short])
    assert merged.t.shape[1] == prob.tables.t.shape[1]
    d = jax.vmap(lc.detect_table, (None, 0))(BASE, jax.tree.map(jnp.asarray, merged))
    assert d.shape[0] == 6 and not np.any(np.asarray(d)[~np.asarray(merged.valid)])


# ---------------------------------------------------------------------------------------------
# The filter settings' space (issue 22)


def _moved_reference(kind, value, span, u):
    """Written from FilterSpace's docstring: a sigma times exp(delta), a probability's logit
    plus delta, the window plus delta seconds (at least 0), delta = span * (2u - 1)."""
    delta = span * (2.0 * u - 1.0)
    if kind == "log":
        return np.asarray(value, float) * math.exp(delta)
    if kind == "logit":
        return 1.0 / (1.0 + math.exp(-(math.log(value / (1.0 - value)) + delta)))
    return max(0.0, value + delta)


@pytest.mark.parametrize("seed", range(3))
def test_filter_space_moves_each_setting_as_documented_and_as_the_config_would(seed):
    cfg = config_mod.merge({"model": {"compass_bias": True}})
    space = space_mod.FilterSpace.of(model=cfg.model.nav_model())
    assert "compass_bias_walk" in space.names and "gyro_bias_walk" not in space.names
    rng = np.random.default_rng(seed)
    unit = rng.uniform(size=(4, space.dim))
    unit[0] = 0.5
    params = space.params(jnp.asarray(unit), cfg.filter_params())
    assert params.gate_prob.shape == (4,) and params.noise.q_xy.shape == (4, 2)
    base = cfg.filter_params()
    # the base point is the base config, bit for bit
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a[0] == b)), params, base))
    for k in range(1, 4):
        changes = space.changes(unit[k], cfg)
        for i, name in enumerate(space.names):
            kind = space_mod._kind(name)
            section = cfg.association if kind != "log" else cfg.noise
            want = _moved_reference(kind, getattr(section, name), space.spans[i], unit[k, i])
            got = changes["association" if kind != "log" else "noise"][name]
            if name == "new_landmark_prob":
                gate = changes["association"]["gate_prob"]
                want = max(want, gate)
            np.testing.assert_allclose(got, want, rtol=1e-12)
        # the config of the written changes filters as the traced settings do
        again = cfg.updated(changes).filter_params()
        jax.tree.map(
            lambda a, b, k=k: np.testing.assert_allclose(np.asarray(a[k]), b, rtol=1e-12),
            params,
            again,
        )
    assert bool(jnp.all(params.new_landmark_prob >= params.gate_prob))


def test_filter_space_refuses_unknown_settings_and_bad_spans():
    with pytest.raises(ValueError, match="cannot search"):
        space_mod.FilterSpace.of(["range_std", "sonar_gain"])
    with pytest.raises(ValueError, match="span"):
        space_mod.FilterSpace(("range_std",), (0.0,))
    empty = space_mod.FilterSpace()
    base = config_mod.merge({}).filter_params()
    p = empty.params(jnp.zeros((3, 0)), base)
    assert p.gate_prob.shape == (3,) and bool(jnp.all(p.gate_prob == base.gate_prob))
