"""The five-rule loop detector against an independent plain-Python reference
(tests/reference_loops.py): the paper's Fig. 1 walk-through, random timelines for both anchors
and rule subsets, the smooth detector's zero-temperature limit, and event scoring."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import loop_closure as L
from jaxslam.contracts import Assoc
from tests import reference_loops as ref


def _inputs(tl) -> L.DetectorInputs:
    return L.DetectorInputs(
        t=jnp.asarray(tl["t"], jnp.float64),
        xy=jnp.asarray(tl["xy"], jnp.float64),
        kind=jnp.asarray(tl["kind"], jnp.int32),
        slot=jnp.asarray(tl["slot"], jnp.int32),
        first_t=jnp.asarray(tl["first_t"], jnp.float64),
        first_xy=jnp.asarray(tl["first_xy"], jnp.float64),
    )


def _params(d: dict) -> L.DetectorParams:
    return L.DetectorParams(
        dt1=jnp.asarray(d["dt1"]),
        dt2=jnp.asarray(d["dt2"]),
        dt3=jnp.asarray(d["dt3"]),
        dist=jnp.asarray(d["dist"]),
        dist_fraction=jnp.asarray(d["dist_fraction"]),
        anchor_spacing=jnp.asarray(d.get("anchor_spacing", 5.0)),
        rules=jnp.asarray(d.get("rules", [True] * 5)),
    )


def _detections(det: L.Detection) -> list[dict]:
    table = L.detections_table(det)
    d = jax.tree.map(np.asarray, det)
    k = np.flatnonzero(d.detected)
    return [
        {
            "t": table["t"][i],
            "slot": table["landmark"][i],
            "return_index": d.return_index[k[i]],
            "loop_start_t": table["loop_start_t"][i],
            "loop_start_x": table["loop_start_x"][i],
            "loop_start_y": table["loop_start_y"][i],
            "deviation": table["deviation"][i],
        }
        for i in range(len(k))
    ]


def _assert_same(ours, theirs):
    assert [d["t"] for d in ours] == pytest.approx([d["t"] for d in theirs])
    for a, b in zip(ours, theirs, strict=True):
        assert a["slot"] == b["slot"] and a["return_index"] == b["return_index"]
        for key in ("loop_start_t", "loop_start_x", "loop_start_y", "deviation"):
            assert a[key] == pytest.approx(b[key], abs=1e-9), key


def test_paper_fig1_walkthrough():
    """No loop at D (too far from C), a loop at E, none at F and G (rule 5), one at I."""
    tl = ref.fig1_timeline()
    det = L.detect(_params(tl["params"]), _inputs(tl), n_max=4, anchor="first")
    times = np.asarray(det.t)[np.asarray(det.detected)]
    np.testing.assert_allclose(times, tl["expected"])
    _assert_same(_detections(det), ref.detect_reference(**_ref_args(tl), params=tl["params"]))
    for point in "DFG":
        k = int(np.argmin(np.abs(np.asarray(tl["t"]) - tl["points"][point])))
        assert not bool(det.detected[k]), point


def _ref_args(tl):
    return {k: np.asarray(tl[k]) for k in ("t", "xy", "kind", "slot", "first_t", "first_xy")}


def random_timeline(seed, steps=500, m=3, n_landmarks=12):
    """A vehicle driving two laps of a circle past a field of landmarks, with returns of the
    landmarks in range (FUSED once the slot exists, else NEW), clutter and empty slots."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.5, 1.5, steps))
    ang = 4 * np.pi * np.arange(steps) / steps
    radius = 60 + rng.normal(0, 3, steps).cumsum() * 0.1
    xy = np.stack([radius * np.cos(ang), radius * np.sin(ang)], 1)
    lms = rng.uniform(-80, 80, (n_landmarks, 2))
    kind = np.zeros((steps, m), np.int64)
    slot = np.full((steps, m), -1)
    first_t = np.zeros((steps, m))
    first_xy = np.zeros((steps, m, 2))
    seen: dict[int, tuple[float, np.ndarray]] = {}
    for k in range(steps):
        near = np.flatnonzero(np.hypot(*(lms - xy[k]).T) < 40)
        rng.shuffle(near)
        for i in range(m):
            u = rng.random()
            if u < 0.1:
                kind[k, i] = Assoc.REJECTED
            elif u < 0.6 and i < len(near):
                j = int(near[i])
                if j in seen:
                    kind[k, i] = Assoc.FUSED
                else:
                    kind[k, i] = Assoc.NEW
                    seen[j] = (t[k], xy[k].copy())
                slot[k, i] = j
                first_t[k, i], first_xy[k, i] = seen[j]
    return {"t": t, "xy": xy, "kind": kind, "slot": slot, "first_t": first_t, "first_xy": first_xy}


def random_settings(rng):
    return {
        "dt1": float(rng.uniform(0, 100)),
        "dt2": float(rng.uniform(10, 200)),
        "dt3": float(rng.uniform(0, 150)),
        "dist": float(rng.uniform(0, 25)),
        "dist_fraction": float(rng.choice([0.0, rng.uniform(0, 0.02)])),
        "anchor_spacing": float(rng.uniform(0.5, 20)),
        "rules": [bool(b) for b in rng.random(5) > 0.2],
    }


@pytest.mark.parametrize("anchor", ["first", "nearest"])
@pytest.mark.parametrize("seed", range(6))
def test_detector_matches_reference_on_random_timelines(seed, anchor):
    tl = random_timeline(seed)
    rng = np.random.default_rng(100 + seed)
    inputs = _inputs(tl)
    for _ in range(8):
        settings = random_settings(rng)
        buffer = int(rng.integers(1, 6))
        det = L.detect(_params(settings), inputs, n_max=12, anchor=anchor, buffer=buffer)
        theirs = ref.detect_reference(
            **_ref_args(tl), params=settings, anchor=anchor, buffer=buffer, n_max=12
        )
        _assert_same(_detections(det), theirs)


def test_settings_sweep_compiles_once_and_equals_separate_runs():
    tl = random_timeline(3)
    inputs = _inputs(tl)
    rng = np.random.default_rng(0)
    settings = [random_settings(rng) for _ in range(16)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[_params(s) for s in settings])

    @jax.jit
    def sweep(p):
        return jax.vmap(lambda q: L.detect(q, inputs, n_max=12, anchor="nearest"))(p)

    det = sweep(batch)
    size = sweep._cache_size()
    sweep(jax.tree.map(lambda x: x * 1.1 if x.dtype != bool else x, batch))
    assert sweep._cache_size() == size
    before = L.detect._cache_size()
    for i, s in enumerate(settings):
        one = L.detect(_params(s), inputs, n_max=12, anchor="nearest")
        np.testing.assert_array_equal(np.asarray(one.detected), np.asarray(det.detected[i]))
    assert L.detect._cache_size() <= before + 1  # new values, one trace at most (first use)


@pytest.mark.parametrize("anchor", ["first", "nearest"])
def test_smooth_detector_converges_to_hard_one(anchor):
    tl = random_timeline(4)
    inputs = _inputs(tl)
    rng = np.random.default_rng(7)
    for _ in range(4):
        settings = random_settings(rng)
        params = _params(settings)
        hard = np.asarray(L.detect(params, inputs, n_max=12, anchor=anchor).detected, float)
        errors = []
        for temperature in (1.0, 1e-2, 1e-4, 1e-6):
            p = np.asarray(L.detect_smooth(params, inputs, temperature, n_max=12, anchor=anchor))
            assert np.all((p >= 0) & (p <= 1))
            errors.append(np.max(np.abs(p - hard)))
        assert errors[-1] < 1e-3, errors
        assert errors[-1] <= errors[0]


def test_smooth_f1_gradient_is_finite_and_matches_finite_differences():
    tl = random_timeline(5)
    inputs = _inputs(tl)
    events = jnp.asarray([[150.0, 260.0], [400.0, 460.0]])
    base = _params({"dt1": 30.0, "dt2": 80.0, "dt3": 60.0, "dist": 12.0, "dist_fraction": 0.0})

    def f1(dist):
        p = L.detect_smooth(base._replace(dist=dist), inputs, 1.0, n_max=12, anchor="nearest")
        return L.smooth_f1(p, inputs.t, events)

    g = jax.grad(f1)(jnp.asarray(12.0))
    h = 1e-4
    fd = (f1(jnp.asarray(12.0 + h)) - f1(jnp.asarray(12.0 - h))) / (2 * h)
    assert np.isfinite(float(g))
    assert float(g) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_event_scoring_matches_reference(seed):
    rng = np.random.default_rng(seed)
    n_ev = int(rng.integers(0, 5))
    starts = np.sort(rng.uniform(0, 1000, n_ev))
    events = np.stack([starts, starts + rng.uniform(0, 80, n_ev)], 1) if n_ev else np.zeros((0, 2))
    t = np.arange(0, 1100, 1.0)
    detected = rng.random(t.size) < 0.004
    tol = float(rng.uniform(0, 30))
    ours = L.score_events(jnp.asarray(detected), jnp.asarray(t), jnp.asarray(events), tol=tol)
    theirs = ref.score_reference(t[detected], [tuple(e) for e in events], tol)
    for key in ("tp", "fp", "fn"):
        assert int(getattr(ours, key)) == theirs[key], key
    for key in ("precision", "recall", "f1"):
        assert float(getattr(ours, key)) == pytest.approx(theirs[key]), key


def test_smooth_f1_of_hard_detections_is_f1_when_windows_do_not_overlap():
    t = np.arange(0, 1000, 1.0)
    events = np.array([[100.0, 150.0], [400.0, 420.0], [800.0, 900.0]])
    rng = np.random.default_rng(1)
    for _ in range(10):
        detected = rng.random(t.size) < 0.005
        hard = L.score_events(jnp.asarray(detected), jnp.asarray(t), jnp.asarray(events))
        soft = L.smooth_f1(jnp.asarray(detected, float), jnp.asarray(t), jnp.asarray(events))
        assert float(soft) == pytest.approx(float(hard.f1), abs=1e-6)


def _expand(table: L.DetectionTable, values, steps: int) -> np.ndarray:
    out = np.zeros(steps, np.asarray(values).dtype)
    valid = np.asarray(table.valid)
    out[np.asarray(table.step)[valid]] = np.asarray(values)[valid]
    return out


@pytest.mark.parametrize("anchor", ["first", "nearest"])
@pytest.mark.parametrize("seed", range(4))
def test_table_detector_equals_scan_detector_and_reference(seed, anchor):
    tl = random_timeline(seed)
    inputs = _inputs(tl)
    steps = tl["t"].size
    rng = np.random.default_rng(200 + seed)
    capacity = L.table_capacity(inputs)
    assert capacity == int(np.sum(np.any(tl["slot"] >= 0, axis=1)))
    for _ in range(6):
        settings = random_settings(rng)
        buffer = int(rng.integers(1, 6))
        table = L.build_table(
            inputs,
            capacity=capacity,
            n_max=12,
            anchor=anchor,
            buffer=buffer,
            anchor_spacing=settings["anchor_spacing"],
        )
        assert not bool(table.overflow)
        ours = _expand(table, L.detect_table(_params(settings), table), steps)
        scan = np.asarray(
            L.detect(_params(settings), inputs, n_max=12, anchor=anchor, buffer=buffer).detected
        )
        theirs = ref.detect_reference(
            **_ref_args(tl), params=settings, anchor=anchor, buffer=buffer, n_max=12
        )
        np.testing.assert_array_equal(ours, scan)
        assert tl["t"][ours] == pytest.approx([d["t"] for d in theirs])
        for temperature in (1.0, 0.05):
            smooth = L.smooth_table(_params(settings), table, temperature)
            full = np.asarray(
                L.detect_smooth(
                    _params(settings), inputs, temperature, n_max=12, anchor=anchor, buffer=buffer
                )
            )
            np.testing.assert_allclose(_expand(table, smooth, steps), full, atol=1e-12)


def test_table_overflow_is_flagged_and_keeps_the_first_steps():
    tl = random_timeline(1)
    inputs = _inputs(tl)
    need = L.table_capacity(inputs)
    table = L.build_table(inputs, capacity=need - 5, n_max=12)
    assert bool(table.overflow)
    kept = np.flatnonzero(np.any(tl["slot"] >= 0, axis=1))[: need - 5]
    np.testing.assert_array_equal(np.asarray(table.step), kept)
    padded = L.build_table(inputs, capacity=need + 3, n_max=12)
    assert not bool(padded.overflow)
    assert np.sum(np.asarray(padded.valid)) == need and np.all(np.asarray(padded.step)[-3:] == -1)
