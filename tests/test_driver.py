"""The one scan driver (``jaxslam.ekf.run_filter``) and its single static argument
(``FilterOptions``): compiles per options, not per parameter values; checkpointed segments give
the plain scan's values and gradients; Monte-Carlo's observe hook against numpy sums of the
full outputs; the options' validation."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import association, contracts, loop_closure, montecarlo
from jaxslam import config as config_mod
from jaxslam import ekf as F
from jaxslam.contracts import Assoc, FilterOptions
from tests import missions

jax.config.update("jax_enable_x64", True)

N_MAX = 10
PARAMS = F.default_params()._replace(tentative_window=jnp.asarray(0.0))


def _mission(steps, seed=0):
    ms = missions.random_mission(seed=seed, steps=steps)
    b0 = F.init_belief(ms["x0"], np.sqrt(np.diag(ms["P0"])), N_MAX)
    return ms, missions.to_inputs(ms), b0


def test_one_name_per_concept():
    assert F.JACOBIANS is contracts.JACOBIANS
    assert association.METHODS is contracts.ASSOCIATION_METHODS
    assert loop_closure.ANCHORS is contracts.ANCHORS
    assert F.FilterOptions is FilterOptions


def test_run_filter_compiles_once_per_options_not_per_params():
    _, inputs, b0 = _mission(12)
    options = FilterOptions(association="nn", max_nodes=17)  # a value no other test compiles
    before = F._drive_jit._cache_size()
    F.run_filter(PARAMS, b0, inputs, options)
    assert F._drive_jit._cache_size() == before + 1
    other = PARAMS._replace(gate_prob=jnp.asarray(0.95), noise=PARAMS.noise._replace(r_range=2.0))
    F.run_filter(other, b0, inputs, options)
    F.run_filter(other, b0, inputs, association="nn", max_nodes=17)  # the keywords: same options
    assert F._drive_jit._cache_size() == before + 1
    F.run_filter(PARAMS, b0, inputs, options.replace(jacobians="fej"))
    assert F._drive_jit._cache_size() == before + 2
    assert hash(options) == hash(FilterOptions(association="nn", max_nodes=17))


@dataclasses.dataclass(frozen=True)
class _Total(F.Observe):
    """A running-sum hook: (sum of the log-likelihood, steps seen); keeps nothing per step."""

    def init(self, belief0):
        return (jnp.zeros((), belief0.mean.dtype), jnp.zeros((), jnp.int32))

    def hook(self, acc, prior, inputs, belief, out, extra):
        return (acc[0] + out.loglik, acc[1] + 1), None

    def finish(self, acc, ys):
        return acc


def test_checkpointed_driver_equals_the_plain_scan_in_values_and_gradient():
    """Segments of 5 steps over 23 (the last one padded): the same outputs to rounding, the
    same gradient of the summed log-likelihood, which also matches central differences; an
    accumulator never sees the padding steps."""
    steps = 23
    _, inputs, b0 = _mission(steps, seed=2)
    known = FilterOptions(association="known")

    plain = F.run_filter(PARAMS, b0, inputs, known)
    segmented = F.run_filter(PARAMS, b0, inputs, known, checkpoint=5)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(segmented), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype
        # the same arithmetic, compiled as a loop of loops: equal to rounding (1e-16)
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-18)

    def loglik(noise, k):
        p = PARAMS._replace(noise=noise)
        return jnp.sum(F.run_filter(p, b0, inputs, known, observe=F.LOGLIK, checkpoint=k)[1])

    # one program each (a gradient taken outside jit compiles two: primal and transpose)
    grad = jax.jit(jax.grad(loglik), static_argnums=1)
    g_plain = grad(PARAMS.noise, 0)
    g_seg = grad(PARAMS.noise, 5)
    for a, b in zip(jax.tree.leaves(g_plain), jax.tree.leaves(g_seg), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-12)
    for name in ("r_range", "r_bearing", "r_heading", "q_phi"):
        x = float(getattr(PARAMS.noise, name))
        h = 1e-6 * x

        def at(v, name=name):
            return float(loglik(PARAMS.noise._replace(**{name: jnp.asarray(v)}), 5))

        fd = (at(x + h) - at(x - h)) / (2 * h)
        assert float(getattr(g_seg, name)) == pytest.approx(fd, rel=1e-5), name
        assert abs(fd) > 1.0  # the parameter matters in this mission

    total, seen = F.run_filter(PARAMS, b0, inputs, known, observe=_Total(), checkpoint=5)[1]
    assert int(seen) == steps
    assert float(total) == pytest.approx(float(np.sum(np.asarray(plain[1].loglik))), rel=1e-12)


def test_montecarlo_observe_hook_equals_numpy_sums_of_the_full_outputs():
    """montecarlo.Scores (what the Monte-Carlo programs keep per step) against the same
    statistics computed with numpy from run_filter's full outputs: NEES, squared error, NIS
    and dof, the pairings against the true identities, and the monitor detector's flags
    against loop_closure.detect afterwards."""
    ms, inputs, b0 = _mission(60, seed=4)
    truth = jnp.asarray(ms["poses"])
    options = FilterOptions(association="nn", anchor="first")
    det = loop_closure.default_detector()._replace(
        dt1=jnp.asarray(1.0), dt2=jnp.asarray(3.0), dt3=jnp.asarray(2.0), dist=jnp.asarray(3.0)
    )
    final, ys = montecarlo._scored_run(PARAMS, b0, inputs, truth, options, det)
    nees, nis_s, dof_s, nis_n, dof_n, sq, pairing, nodes, loops, nis_cv, dof_cv = map(
        np.asarray, ys
    )
    f_full, out = F.run_filter(PARAMS, b0, inputs, options)
    o = jax.tree.map(np.asarray, out)
    t = np.asarray(ms["poses"])

    e = o.pose[:, :3] - t[:, :3]
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    want_nees = np.einsum(
        "ti,ti->t", e, np.linalg.solve(o.pose_cov[:, :3, :3], e[..., None])[..., 0]
    )
    np.testing.assert_allclose(nees, want_nees, rtol=1e-9)
    np.testing.assert_allclose(sq, e[:, 0] ** 2 + e[:, 1] ** 2, rtol=1e-12)
    for got, name in ((nis_s, "nis_sonar"), (nis_n, "nis_nav"), (nodes, "assoc_nodes")):
        np.testing.assert_array_equal(got, getattr(o, name), err_msg=name)
    np.testing.assert_array_equal(dof_s, o.dof_sonar)
    np.testing.assert_array_equal(dof_n, o.dof_nav)
    np.testing.assert_array_equal(nis_cv, np.stack([o.nis_compass, o.nis_dvl], axis=1))
    np.testing.assert_array_equal(dof_cv, np.stack([o.dof_compass, o.dof_dvl], axis=1))

    # pairings from the outputs alone: a landmark's label is the true id of the return that
    # started it (no landmark is removed: tentative_window = 0)
    ids = np.asarray(ms["sonar_id"])
    real = np.asarray(ms["sonar_valid"]) & (ids >= 0)
    label = {}  # uid -> true id
    want = np.zeros((ids.shape[0], 4), int)
    for k in range(ids.shape[0]):
        labels_before = set(label.values())
        mapped = real[k] & np.isin(ids[k], list(labels_before))
        for j in np.flatnonzero(o.assoc_kind[k] == Assoc.NEW):
            label[int(o.assoc_uid[k, j])] = int(ids[k, j])
        fused = o.assoc_kind[k] == Assoc.FUSED
        lab = np.array([label.get(int(u), -2) for u in o.assoc_uid[k]])
        right = fused & real[k] & (lab == ids[k])
        want[k] = [
            right.sum(),
            (fused & ~right).sum(),
            mapped.sum(),
            (mapped & (o.assoc_kind[k] == Assoc.NEW)).sum(),
        ]
    np.testing.assert_array_equal(pairing, want)
    assert want[:, 0].sum() > 20 and want[:, 2].sum() > 20  # the case exercises the pairings

    detected = loop_closure.detect(
        det, loop_closure.inputs_from_outputs(out), n_max=N_MAX, anchor="first"
    ).detected
    np.testing.assert_array_equal(loops, np.asarray(detected))
    assert int(final.counts.fused) == int(f_full.counts.fused)


@pytest.mark.parametrize(
    ("field", "value", "error"),
    [
        ("association", "icp", ValueError),
        ("jacobians", "first", ValueError),
        ("anchor", "last", ValueError),
        ("max_nodes", 0, ValueError),
        ("nav_gate_streak", -1, ValueError),
        ("buffer", True, TypeError),  # other wrong types: the beartype hook refuses them first
        ("checkpoint", -1, ValueError),
    ],
)
def test_filter_options_refuse_bad_fields_in_one_line_naming_the_field(field, value, error):
    for make in (
        lambda: FilterOptions(**{field: value}),
        lambda: FilterOptions().replace(**{field: value}),
    ):
        with pytest.raises(error) as info:
            make()
        message = str(info.value)
        assert message.startswith(field) and "\n" not in message, message


def test_run_filter_keywords_build_the_options_and_refuse_others():
    _, inputs, b0 = _mission(12)
    with pytest.raises(ValueError, match=r"^max_nodes must be at least 1"):
        F.run_filter(PARAMS, b0, inputs, FilterOptions(), max_nodes=0)
    with pytest.raises(TypeError, match=r"options must be a jaxslam\.FilterOptions, got dict"):
        F.run_filter(PARAMS, b0, inputs, {"association": "nn"})


def test_config_options():
    cfg = config_mod.merge(
        {
            "association": {"method": "jcbb", "max_nodes": 7, "nav_gate_streak": 2},
            "detector": {"anchor": "first", "buffer": 3},
            "filter": {"jacobians": "fej"},
        }
    )
    assert cfg.options() == FilterOptions(
        association="jcbb", jacobians="fej", max_nodes=7, nav_gate_streak=2, anchor="first",
        buffer=3,
    )  # fmt: skip
    assert config_mod.merge({}).options() == FilterOptions()
    assert cfg.options(loop_gate=True).loop_gate


def test_misspelt_keywords_are_refused_by_name():
    """run_filter's FilterOptions keywords and step_inputs' readings are checked: a misspelt
    one is a TypeError naming it, before anything is traced; the right ones are accepted."""
    _, inputs, b0 = _mission(3)
    with pytest.raises(TypeError, match="'assocation'"):
        F.run_filter(PARAMS, b0, inputs, assocation="icnn")
    with pytest.raises(TypeError, match="'compas'"):
        contracts.step_inputs(np.ones(3), np.zeros((3, 3)), compas=np.zeros(3))
    got = contracts.step_inputs(np.ones(3), np.zeros((3, 3)), compass=np.full(3, 0.5))
    np.testing.assert_array_equal(got.compass, np.full(3, 0.5))
    np.testing.assert_array_equal(got.compass_count, np.ones(3, np.int32))
    assert got.sonar.shape == (3, 0, 2) and got.fix_count.dtype == np.int32
    assert set(F.RUN_FILTER_OVERRIDES) <= {f.name for f in dataclasses.fields(FilterOptions)}
