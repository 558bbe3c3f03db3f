"""Association against an independent brute-force numpy reference (tests/reference_association).

Thousands of random small problems (m <= 6 returns, N <= 10 landmarks), with clutter and with
ambiguous (pairwise close) landmarks: the gate's D^2, ICNN's greedy pairing and JCBB's optimum
over all hypotheses must agree with plain enumeration.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.association import (
    Assoc,
    JointModel,
    Returns,
    associate,
    chi2_2dof,
    chi2_even_quantiles,
    gate,
)
from tests import reference_association as ref

NEW_PROB = 0.9999


def _problems(seed, count, m, n, clutter, ambiguous):
    rng = np.random.default_rng(seed)
    probs = [
        ref.random_problem(rng, m, n, clutter=clutter, ambiguous=ambiguous) for _ in range(count)
    ]
    batch = {k: np.stack([p[k] for p in probs]) for k in probs[0]}
    batch["gate_prob"] = rng.choice([0.9, 0.99, 0.999], size=count)
    return probs, batch


@partial(jax.jit, static_argnames=("method", "max_candidates"))
def _associate_batch(method, batch, max_nodes, max_candidates):
    def one(mean, cov, active, z, valid, r_range, r_bearing, gate_prob):
        g = gate(mean, cov, active, z, r_range, r_bearing)
        m, n = z.shape[0], active.shape[0]
        return associate(
            method,
            g,
            Returns(z, valid, jnp.full(m, -1)),
            active,
            jnp.full(n, -1),
            gate_prob,
            jnp.asarray(NEW_PROB),
            joint=JointModel(cov, r_range, r_bearing),
            max_nodes=max_nodes,
            max_candidates=max_candidates,
        ), g.d2

    keys = ("mean", "cov", "active", "z", "valid", "r_range", "r_bearing", "gate_prob")
    return jax.vmap(one)(*[jnp.asarray(batch[k]) for k in keys])


CASES = [  # (m, N, clutter, ambiguous, problems)
    (1, 1, 0.0, False, 100),
    (2, 3, 0.0, False, 200),
    (3, 5, 0.3, False, 300),
    (4, 6, 0.0, True, 300),
    (5, 8, 0.2, True, 300),
    (6, 10, 0.0, True, 300),
    (6, 10, 0.4, True, 300),
    (6, 4, 0.5, False, 200),  # more returns than landmarks
]


def _args(p):
    return (p["mean"], p["cov"], p["active"], p["z"], p["valid"], p["r_range"], p["r_bearing"])


@pytest.mark.parametrize("m,n,clutter,ambiguous,count", CASES)
def test_gate_icnn_and_jcbb_match_brute_force(m, n, clutter, ambiguous, count):
    probs, batch = _problems(1000 * m + n, count, m, n, clutter, ambiguous)
    icnn, d2 = _associate_batch("icnn", batch, 10**6, n)
    jcbb, _ = _associate_batch("jcbb", batch, 10**6, n)
    assert not np.any(np.asarray(jcbb.truncated))
    differ = 0
    for b, p in enumerate(probs):
        gp = float(batch["gate_prob"][b])
        d2_ref = ref.gating_reference(*_args(p))
        ok = p["valid"]  # the reference marks invalid returns with +inf
        np.testing.assert_allclose(np.asarray(d2[b])[ok], d2_ref[ok], rtol=1e-7, atol=1e-9)
        slots_icnn = ref.icnn_reference(*_args(p), gp)
        slots_jcbb, _ = ref.jcbb_reference(*_args(p), gp)
        np.testing.assert_array_equal(np.asarray(icnn.slot[b]), slots_icnn, err_msg=f"icnn {b}")
        np.testing.assert_array_equal(np.asarray(jcbb.slot[b]), slots_jcbb, err_msg=f"jcbb {b}")
        differ += int(np.any(slots_icnn != slots_jcbb))
        # Unpaired returns: NEW beyond the second gate of every landmark, else ambiguous.
        for kinds, slots in ((icnn.kind[b], slots_icnn), (jcbb.kind[b], slots_jcbb)):
            for i in range(m):
                if not p["valid"][i]:
                    expect = Assoc.NONE
                elif p["z"][i, 0] <= 0:  # a non-positive range is not a reading
                    expect = Assoc.INVALID
                elif slots[i] >= 0:
                    expect = Assoc.FUSED
                elif np.min(d2_ref[i]) > -2 * np.log1p(-NEW_PROB):
                    expect = Assoc.NEW
                else:
                    expect = Assoc.REJECTED
                assert int(kinds[i]) == expect
    if ambiguous and m >= 4:
        assert differ > 0  # the cases do exercise where the two methods disagree


def test_jcbb_work_bound_returns_best_so_far_and_reports_it():
    probs, batch = _problems(7, 200, 6, 10, 0.2, True)
    full, _ = _associate_batch("jcbb", batch, 10**6, 10)
    cut, _ = _associate_batch("jcbb", batch, 3, 10)
    nodes_full = np.asarray(full.nodes)
    truncated = np.asarray(cut.truncated)
    assert np.all(np.asarray(cut.nodes) <= 3)
    np.testing.assert_array_equal(truncated, nodes_full > 3)
    assert truncated.any()
    count_full = np.sum(np.asarray(full.slot) >= 0, axis=1)
    count_cut = np.sum(np.asarray(cut.slot) >= 0, axis=1)
    assert np.all(count_cut <= count_full)
    # What a truncated search returns is still a valid hypothesis: jointly compatible, each
    # pairing individually compatible, no landmark used twice.
    for b in np.flatnonzero(truncated):
        p = probs[b]
        slots = np.asarray(cut.slot[b])
        used = slots[slots >= 0]
        assert len(set(used)) == len(used)
        if len(used):
            r = np.broadcast_to(_r(p), (len(slots), 2, 2))
            d2_joint = ref.joint_d2(p["mean"], p["cov"], p["z"], r, slots)
            assert d2_joint < ref.chi2_quantile(float(batch["gate_prob"][b]), 2 * len(used))


def _r(p):
    return np.diag([p["r_range"] ** 2, p["r_bearing"] ** 2])


def test_candidate_limit_is_reported():
    probs, batch = _problems(9, 100, 4, 10, 0.0, True)
    limited, d2 = _associate_batch("jcbb", batch, 10**6, 1)
    compat = np.asarray(d2) < chi2_2dof(batch["gate_prob"])[:, None, None]
    compat &= batch["valid"][:, :, None]
    several = np.any(compat.sum(axis=2) > 1, axis=1)
    np.testing.assert_array_equal(np.asarray(limited.truncated), several)


def test_icnn_and_nn_exclusion():
    """ICNN never gives one landmark to two returns; plain NN may."""
    _, batch = _problems(3, 300, 6, 4, 0.0, True)
    icnn, _ = _associate_batch("icnn", batch, 1, 4)
    nn, _ = _associate_batch("nn", batch, 1, 4)

    def dup(slots):
        s = np.asarray(slots)
        return [len(set(r[r >= 0])) < np.sum(r >= 0) for r in s]

    assert not any(dup(icnn.slot))
    assert any(dup(nn.slot))


def test_jcbb_without_its_joint_model_and_an_unknown_method_are_refused():
    """JCBB needs the belief's covariance and the sonar noise; without them, or with a method
    that does not exist, associate raises (at trace time) instead of guessing."""
    _, batch = _problems(1, 1, 3, 4, 0.0, False)
    b = {k: jnp.asarray(v[0]) for k, v in batch.items()}
    g = gate(b["mean"], b["cov"], b["active"], b["z"], b["r_range"], b["r_bearing"])
    returns = Returns(b["z"], b["valid"], jnp.full(3, -1))
    labels = jnp.full(4, -1)
    with pytest.raises(ValueError, match="needs joint"):
        associate("jcbb", g, returns, b["active"], labels, b["gate_prob"], NEW_PROB)
    with pytest.raises(ValueError, match="unknown association method 'jcb'"):
        associate("jcb", g, returns, b["active"], labels, b["gate_prob"], NEW_PROB)
    ok = associate("icnn", g, returns, b["active"], labels, b["gate_prob"], NEW_PROB)
    assert ok.slot.shape == (3,)


@pytest.mark.parametrize("prob", [0.5, 0.9, 0.99, 0.999, 0.9999])
def test_chi2_even_quantiles_match_reference(prob):
    q = np.asarray(chi2_even_quantiles(jnp.asarray(prob), 8))
    assert q[0] == 0.0
    for k in range(1, 9):
        assert q[k] == pytest.approx(ref.chi2_quantile(prob, 2 * k), rel=1e-9)
    assert q[1] == pytest.approx(float(chi2_2dof(jnp.asarray(prob))), rel=1e-9)


def test_jcbb_gate_sweep_compiles_once():
    _, batch = _problems(5, 20, 3, 4, 0.0, False)
    f = jax.jit(lambda gp, nodes: _associate_batch("jcbb", {**batch, "gate_prob": gp}, nodes, 4))
    f(jnp.asarray(batch["gate_prob"]), jnp.asarray(100))
    before = f._cache_size()
    f(jnp.asarray(batch["gate_prob"]) * 0 + 0.95, jnp.asarray(50))
    assert f._cache_size() == before


@pytest.mark.parametrize("method", ["icnn", "jcbb"])
def test_exclusive_returns_start_the_neighbour_a_taken_landmark_hides(method):
    """Two returns of one step near one mapped landmark (a cluster whose second member is not
    mapped yet): one fuses; the other is ambiguous (rejected) unless each landmark gives at
    most one return a step, when it starts the neighbour. A return near a landmark nobody
    took stays ambiguous either way."""
    n_max = 3
    mean = np.zeros(5 + 2 * n_max)
    mean[5:9] = [4.0, 0.0, 0.0, 6.0]  # landmark 0 ahead, landmark 1 to the left
    cov = np.eye(5 + 2 * n_max) * 1e-4
    cov[:5, :5] = np.diag([1e-4, 1e-4, 1e-6, 1e-4, 1e-4])
    active = np.array([True, True, False])
    # returns: at landmark 0, 0.3 m beside it (a cluster member), and off landmark 1
    # (0.8 m: between the gates of 1 alone, which no other return took)
    z = np.array([[4.0, 0.0], [4.0, 0.3 / 4.0], [6.0, np.pi / 2 + 0.8 / 6.0]])
    r_range, r_bearing = 0.1, 0.03
    g = gate(
        jnp.asarray(mean), jnp.asarray(cov), jnp.asarray(active), jnp.asarray(z), r_range, r_bearing
    )
    # the setting the test needs: return 1 inside landmark 0's fuse gate only, return 2
    # between landmark 1's gates
    d2 = np.asarray(g.d2)
    gate_q, new_q = float(chi2_2dof(0.999)), float(chi2_2dof(0.999999))
    assert d2[1, 0] < gate_q and d2[1, 1] > new_q and gate_q < d2[2, 1] < new_q

    def run(exclusive):
        return associate(
            method,
            g,
            Returns(jnp.asarray(z), jnp.ones(3, bool), jnp.full(3, -1), exclusive),
            jnp.asarray(active),
            jnp.full(n_max, -1),
            jnp.asarray(0.999),
            jnp.asarray(0.999999),
            joint=JointModel(jnp.asarray(cov), r_range, r_bearing),
        )

    plain, exclusive = run(False), run(True)
    assert list(np.asarray(plain.kind)) == [Assoc.FUSED, Assoc.REJECTED, Assoc.REJECTED]
    assert list(np.asarray(exclusive.kind)) == [Assoc.FUSED, Assoc.NEW, Assoc.REJECTED]
    assert int(plain.slot[0]) == int(exclusive.slot[0]) == 0
