"""Capacity that follows the map (jaxslam.capacity, runner.run_segments with ``grow``): the
ladder against brute force, resizing a belief, and the growing run against the plain run at
full capacity, for a batch of missions that cross several rungs, under jax.grad, with each
rung compiled once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import capacity, runner
from jaxslam.ekf import FilterOptions, default_params, init_belief
from tests.missions import random_mission, to_inputs


@pytest.mark.parametrize("ceiling", [1, 5, 31, 32, 33, 64, 100, 1024])
@pytest.mark.parametrize("first", [4, 32])
def test_ladder_against_brute_force(ceiling, first):
    rungs = capacity.ladder(ceiling, first)
    assert rungs[-1] == ceiling
    assert all(b > a for a, b in zip(rungs, rungs[1:], strict=False))
    # every rung below the ceiling is first * 2**k or first * 1.5 * 2**k, and none is missing
    below = [first * 2**k for k in range(12)] + [first * 3 * 2**k // 2 for k in range(12)]
    assert set(rungs[:-1]) == {r for r in below if r < ceiling}
    assert all(b <= 1.5 * a or a == rungs[-2] for a, b in zip(rungs, rungs[1:], strict=False))
    for slots in range(0, ceiling + 3):
        fits = [r for r in rungs if r >= slots]
        assert capacity.rung_for(slots, ceiling, first) == (min(fits) if fits else ceiling)
    for r in rungs:
        above = [q for q in rungs if q > r]
        assert capacity.next_rung(r, ceiling, first) == (above[0] if above else ceiling)


def _belief_with_landmarks(n_max, used, batch=()):
    """A belief whose slots ``used`` are active with distinct values everywhere."""
    b = init_belief(np.zeros(5), np.full(5, 0.1), n_max)
    rng = np.random.default_rng(0)
    n = b.mean.shape[0]
    a = rng.standard_normal((n, n))
    keep = np.concatenate([np.ones(5, bool), np.repeat(np.isin(np.arange(n_max), used), 2)])
    cov = np.where(keep[:, None] & keep[None, :], a @ a.T, 0.0)
    active = np.isin(np.arange(n_max), used)
    b = b._replace(
        mean=jnp.asarray(np.where(keep, rng.standard_normal(n), 0.0)),
        cov=jnp.asarray(cov),
        active=jnp.asarray(active),
        label=jnp.asarray(np.where(active, np.arange(n_max), -1), jnp.int32),
        uid=jnp.asarray(np.where(active, np.arange(n_max) + 7, -1), jnp.int32),
        obs_count=jnp.asarray(active * 3, jnp.int32),
        first_seen_t=jnp.asarray(active * 1.5),
        first_seen_pose=jnp.asarray(active[:, None] * np.ones((n_max, 3))),
        first_landmarks=jnp.asarray(active[:, None] * np.ones((n_max, 2))),
    )
    for size in reversed(batch):
        b = jax.tree.map(lambda x, size=size: jnp.stack([x] * size), b)
    return b


@pytest.mark.parametrize("batch", [(), (3,)])
def test_resize_pads_like_init_belief_and_cuts_back(batch):
    small = _belief_with_landmarks(6, [0, 2, 5], batch)
    big = capacity.resize(small, 11)
    fresh = init_belief(np.zeros(5), np.full(5, 0.1), 11)
    assert big.n_max == 11 and big.mean.shape[-1] == 5 + 22
    for name in small._fields:
        if name == "counts":
            continue
        a, b, f = (
            np.asarray(getattr(small, name)),
            np.asarray(getattr(big, name)),
            getattr(fresh, name),
        )
        f = np.asarray(f)
        if name == "cov":
            np.testing.assert_array_equal(b[..., :17, :17], a)
            assert not np.any(b[..., 17:, :]) and not np.any(b[..., :, 17:])
        elif name == "mean":
            np.testing.assert_array_equal(b[..., :17], a)
            assert not np.any(b[..., 17:])
        elif f.ndim and f.shape[0] == 11:  # per slot: the new slots as init_belief makes them
            axis = len(batch)
            np.testing.assert_array_equal(np.take(b, np.arange(6), axis=axis), a)
            new = np.take(b, np.arange(6, 11), axis=axis)
            np.testing.assert_array_equal(new, np.broadcast_to(f[6:], new.shape))
        else:
            np.testing.assert_array_equal(b, a)
    back = capacity.resize(big, 6)
    for x, y in zip(jax.tree.leaves(back), jax.tree.leaves(small), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert capacity.slots_in_use(big) == 6
    with pytest.raises(ValueError, match="slot 5 is in use"):
        capacity.resize(big, 5)


def _batch(seeds, steps, n_landmarks):
    """Missions of the tests' own generator, stacked on a leading axis."""
    inputs = [to_inputs(random_mission(s, steps, 3, n_landmarks, clutter=0.15)) for s in seeds]
    return jax.tree.map(lambda *a: jnp.stack(a), *inputs)


def _assert_same(a_tree, b_tree, rtol=1e-9, atol=1e-12):
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(a_tree), jax.tree.leaves(b_tree), strict=True
    ):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, path
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(b, a, rtol=rtol, atol=atol, err_msg=str(path))
        else:
            np.testing.assert_array_equal(b, a, err_msg=str(path))


@pytest.mark.parametrize("segment", [6, 40])  # 40: rungs fill inside a segment (run again)
def test_growing_run_equals_the_full_capacity_run(monkeypatch, segment):
    seeds, steps, ceiling = (0, 1, 2), 120, 24
    inputs = _batch(seeds, steps, 30)
    b0 = jax.tree.map(
        lambda *a: jnp.stack(a), *[init_belief(np.zeros(5), np.full(5, 0.1), ceiling)] * 3
    )
    params = default_params(jnp.float64)
    # a setting no other test compiles: the cache counts this test's compiles only
    options = FilterOptions(association="icnn", max_nodes=977 + segment)
    full_final, full_out = runner.run_batch(params, b0, inputs, options, "map")
    # the map fills even the ceiling in some missions: that must be reproduced as well
    assert int(np.asarray(full_final.counts.landmark_overflow).sum()) > 0
    used = capacity.slots_in_use(full_final)
    assert used > 16  # the missions cross the rungs 8, 12 and 16

    calls, real = [], runner.run_batch
    before = real._cache_size()

    def record(params, belief, inputs, options, mode):
        calls.append(belief.n_max)
        return real(params, belief, inputs, options=options, mode=mode)

    monkeypatch.setattr(runner, "run_batch", record)
    final, out = runner.run_segments(params, b0, inputs, options, "map", segment, first_rung=8)
    _assert_same(full_out, out)
    _assert_same(full_final, final)
    rungs = sorted(set(calls))
    assert rungs[0] == 8 and rungs[-1] >= capacity.rung_for(used, ceiling, 8)
    assert len(rungs) == 4  # 8, 12, 16, 24
    assert real._cache_size() - before == len(rungs)  # one compile per rung, none within
    if segment == 40:  # a rung filled inside a segment: that segment ran again
        assert len(calls) > steps // segment
    # the rungs never shrink and cost follows the map: most steps ran below the ceiling
    assert calls == sorted(calls)


def test_growing_run_under_grad(monkeypatch):
    """Two rungs (8, then the ceiling 12): each rung's forward and reverse programs compile
    for the segments, and the gradient through the growth equals the full-capacity one (the
    segmented run at the ceiling: its values equal one scan's, tested above, and so do its
    gradients, tests/test_driver.py), and central differences."""
    steps, ceiling = 40, 12
    inputs = _batch((3, 4), steps, 14)
    b0 = jax.tree.map(
        lambda *a: jnp.stack(a), *[init_belief(np.zeros(5), np.full(5, 0.1), ceiling)] * 2
    )
    options = FilterOptions(association="icnn")

    def loss(r_range, run):
        params = default_params(jnp.float64)
        params = params._replace(noise=params.noise._replace(r_range=r_range))
        final, out = run(params)
        return jnp.sum(out.pose[..., :2] ** 2) + jnp.sum(final.mean[..., :3])

    def full(params):  # at the ceiling throughout, in the same segments (the same programs)
        return runner.run_segments(params, b0, inputs, options, "vmap", 10, grow=False)

    calls, real = [], runner.run_batch

    def record(params, belief, inputs, options, mode):
        calls.append(belief.n_max)
        return real(params, belief, inputs, options=options, mode=mode)

    def grown(params):
        with monkeypatch.context() as m:
            m.setattr(runner, "run_batch", record)
            return runner.run_segments(params, b0, inputs, options, "vmap", 10, first_rung=8)

    r = jnp.asarray(0.5)
    g_full = jax.grad(loss)(r, full)
    g_grown = jax.grad(loss)(r, grown)
    assert np.isfinite(float(g_full)) and abs(float(g_full)) > 0
    np.testing.assert_allclose(float(g_grown), float(g_full), rtol=1e-8)
    assert sorted(set(calls)) == [8, 12]  # the maps outgrew the first rung
    # and the gradient is the derivative: central differences of the growing run
    h = 1e-5
    fd = (float(loss(r + h, grown)) - float(loss(r - h, grown))) / (2 * h)
    np.testing.assert_allclose(float(g_grown), fd, rtol=1e-4)
