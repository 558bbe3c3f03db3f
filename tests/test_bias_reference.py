"""The bias states and position fixes (issue 20) against the independent numpy reference.

``tests/reference_ekf.py`` gains the bias states (gyro bias, compass bias, DVL scale, DVL
misalignment) and position fixes, written from the equations with hand-derived Jacobians;
here those Jacobians are checked against finite differences, the reference against itself
(bias states that cannot move are the paper's model; the bias estimates head for the truth of
a simulated mission), and then jaxslam's filter against it to 1e-9 (float64) through the
public API only, on small missions simulated below with known true biases.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import ekf as F
from jaxslam.contracts import Assoc, FilterOptions, NavModel
from tests import missions
from tests import reference_ekf as ref

T, M, N_MAX = 240, 3, 8
TOL = 1e-9
DT = 0.5
BIASES = ref.BIAS_ORDER
# The true biases of the simulated missions (the vehicle's gyro reads w + b_w, its compass
# phi + b_c, its DVL (1 + s) R(m) v).
TRUE_BIAS = {"gyro_bias": 0.004, "compass_bias": 0.06, "dvl_scale": 0.03, "dvl_misalignment": 0.03}
# Bias noise unlike the defaults and unlike each other, so that a field read in the wrong
# place shows; the references have no compass/DVL outlier gate and keep every landmark.
BIAS_NOISE = {
    "gyro_bias_std": 0.01,
    "gyro_bias_walk": 3e-4,
    "compass_bias_std": 0.1,
    "compass_bias_walk": 2e-3,
    "dvl_scale_std": 0.05,
    "dvl_scale_walk": 5e-4,
    "dvl_misalignment_std": 0.04,
}
_D = F.default_params()
PARAMS = _D._replace(
    nav_gate_prob=jnp.asarray(1.0),
    tentative_window=jnp.asarray(0.0),
    noise=_D.noise._replace(**{k: jnp.asarray(v) for k, v in BIAS_NOISE.items()}),
)
NOISE = {k: np.asarray(v, np.float64) for k, v in PARAMS.noise._asdict().items()}
P0_POSE = np.diag([0.1, 0.1, 0.01, 0.02, 0.02]) ** 2


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------------------------------
# A small simulator with known biases (numpy; independent of jaxslam.sim)
# ------------------------------------------------------------------------------------------


def biased_mission(seed, steps=T, m=M, n_landmarks=6, clutter=0.0, fix_every=0, bias=None):
    """A vehicle on a loop among well-separated landmarks, its sensors biased by ``bias``
    (default TRUE_BIAS). Compass and DVL counts cycle through 0/1/2; with ``fix_every`` a
    position fix (count 1 or 2, std 0.5-2 m) every that many steps."""
    bias = TRUE_BIAS if bias is None else bias
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * DT
    u_true = np.stack(
        [0.02 * np.sin(0.05 * t), 0.01 * np.cos(0.03 * t), 0.05 + 0.02 * np.sin(0.02 * t)], 1
    )
    pose = np.array([0.0, 0.0, 0.3, 1.0, 0.1])
    poses = []
    for k in range(steps):
        pose, _ = ref.predict_pose(pose, DT, *u_true[k])
        pose[3:5] += 0.003 * rng.standard_normal(2)  # the truth's own velocity walk
        poses.append(pose)
    poses = np.array(poses)
    landmarks = []
    while len(landmarks) < n_landmarks:  # beside the track, at least 6 m apart
        p = poses[rng.integers(steps), :2]
        ang = rng.uniform(-np.pi, np.pi)
        c = p + rng.uniform(4.0, 10.0) * np.array([np.cos(ang), np.sin(ang)])
        if all(np.hypot(*(c - q)) > 6.0 for q in landmarks):
            landmarks.append(c)
    landmarks = np.array(landmarks)

    sr, sb = np.zeros((steps, m)), np.zeros((steps, m))
    sid, valid = np.full((steps, m), -1), np.zeros((steps, m), bool)
    for k in range(steps):
        d = landmarks - poses[k, :2]
        near = np.flatnonzero(np.hypot(d[:, 0], d[:, 1]) < 20.0)
        for j, lm in enumerate(rng.permutation(near)[:m]):
            if rng.random() < clutter:
                sr[k, j], sb[k, j], valid[k, j] = rng.uniform(2, 15), rng.uniform(-1, 1), True
                continue
            if rng.random() < 0.2:
                continue
            sr[k, j] = np.hypot(*d[lm]) + 0.1 * rng.standard_normal()
            sb[k, j] = wrap(
                np.arctan2(d[lm, 1], d[lm, 0]) - poses[k, 2] + 0.005 * rng.standard_normal()
            )
            sid[k, j], valid[k, j] = lm, True

    k = np.arange(steps)
    b_w, b_c = bias["gyro_bias"], bias["compass_bias"]
    s, mis = bias["dvl_scale"], bias["dvl_misalignment"]
    rot = np.array([[np.cos(mis), -np.sin(mis)], [np.sin(mis), np.cos(mis)]])
    u = u_true + np.array([0.005, 0.005, 0.0005]) * rng.standard_normal(u_true.shape)
    u[:, 2] += b_w
    fix_count = np.zeros(steps, int)
    fix_std = np.ones(steps)
    if fix_every:
        on = k % fix_every == fix_every // 2
        fix_count[on] = 1 + (k[on] // fix_every) % 2
        fix_std[on] = rng.uniform(0.5, 2.0, on.sum())
    fix = poses[:, :2] + (fix_std / np.sqrt(np.maximum(fix_count, 1)))[:, None] * (
        rng.standard_normal((steps, 2))
    )
    return dict(
        x0=poses[0] + np.array([0.05, -0.05, 0.005, 0.01, -0.01]),
        P0=P0_POSE,
        dt=np.full(steps, DT),
        u=u,
        compass=wrap(poses[:, 2] + b_c + 0.01 * rng.standard_normal(steps)),
        compass_count=np.where(k % 2 == 0, 1 + (k % 3 == 0), 0),
        dvl=(1 + s) * poses[:, 3:5] @ rot.T + 0.02 * rng.standard_normal((steps, 2)),
        dvl_count=np.where(k % 3 == 1, 1 + (k % 2), 0),
        sonar_range=sr,
        sonar_bearing=sb,
        sonar_id=sid,
        sonar_valid=valid,
        fix=fix,
        fix_std=fix_std,
        fix_count=fix_count,
        poses=poses,
        landmarks=landmarks,
    )


REF_KEYS = ("x0", "P0", "dt", "u", "compass", "compass_count", "dvl", "dvl_count")
REF_KEYS += ("sonar_range", "sonar_bearing", "sonar_id", "sonar_valid")


def run_ref(ms, names=None, fixes=True, **options):
    extra = {k: ms[k] for k in ("fix", "fix_std", "fix_count")} if fixes else {}
    return ref.run_reference(*[ms[k] for k in REF_KEYS], NOISE, **options, model=names, **extra)


# ------------------------------------------------------------------------------------------
# The reference's Jacobians against finite differences
# ------------------------------------------------------------------------------------------

SUBSETS = [c for r in range(5) for c in itertools.combinations(BIASES, r)]


def numeric_jacobian(f, x, h=1e-6):
    x = np.asarray(x, np.float64)
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.atleast_1d(f(x + e)) - np.atleast_1d(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def random_nav(rng, names):
    pose = [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-2.5, 2.5)]
    pose += list(rng.uniform(-1.5, 1.5, 2))
    return np.array(pose + list(rng.uniform(-0.2, 0.2, len(names))))


def check_jacobians_at(rng, names):
    nav = random_nav(rng, names)
    dt, ax, ay, w = rng.uniform(0.1, 1.0), *rng.uniform(-0.3, 0.3, 3)
    new, F_an = ref.predict_nav(nav, dt, ax, ay, w, names)
    assert new.shape == nav.shape and np.all(new[5:] == nav[5:])  # biases constant
    F_num = numeric_jacobian(lambda v: ref.predict_nav(v, dt, ax, ay, w, names)[0], nav)
    np.testing.assert_allclose(F_an, F_num, rtol=1e-7, atol=1e-8)
    for model in (ref.compass_model, ref.dvl_model):
        _, H_an = model(nav, names)
        H_num = numeric_jacobian(lambda v, model=model: model(v, names)[0], nav)
        np.testing.assert_allclose(np.atleast_2d(H_an), H_num, rtol=1e-7, atol=1e-8)
    lm = nav[:2] + rng.uniform(3, 20) * np.array([np.cos(w * 9), np.sin(w * 9)])
    _, Hp, Hm = ref.range_bearing(nav[:3], lm)
    H_num = numeric_jacobian(lambda p: ref.range_bearing(p, lm)[0], nav[:3])
    np.testing.assert_allclose(Hp, H_num, atol=1e-7)
    H_num = numeric_jacobian(lambda q: ref.range_bearing(nav[:3], q)[0], lm)
    np.testing.assert_allclose(Hm, H_num, atol=1e-7)


@pytest.mark.parametrize("names", SUBSETS, ids=lambda c: "+".join(c) or "none")
def test_reference_jacobians_match_finite_differences(names):
    rng = np.random.default_rng(len(names) + 10 * sum(map(len, names)))
    for _ in range(5):
        check_jacobians_at(rng, names)
    # and the models are what the equations say, at a hand-picked point
    nav = np.array([1.0, 2.0, 0.5, 1.2, -0.3, *[0.1 * (i + 1) for i in range(len(names))]])
    b = dict(zip(names, nav[5:], strict=True))
    h_c, _ = ref.compass_model(nav, names)
    assert h_c == pytest.approx(0.5 + b.get("compass_bias", 0.0), abs=1e-15)
    mis = b.get("dvl_misalignment", 0.0)
    rot = np.array([[np.cos(mis), -np.sin(mis)], [np.sin(mis), np.cos(mis)]])
    # the DVL reads the velocity entries: u = (1 + s) R(m) v_body with a scale or misalignment
    # state, v_body without; the position moves with v_body = R(m)^T u / (1 + s)
    h_v, _ = ref.dvl_model(nav, names)
    np.testing.assert_allclose(h_v, nav[3:5], atol=1e-15)
    new, _ = ref.predict_nav(nav, 0.5, 0.0, 0.0, 0.2, names)
    assert new[2] == pytest.approx(0.5 + (0.2 - b.get("gyro_bias", 0.0)) * 0.5, abs=1e-15)
    body = rot.T @ nav[3:5] / (1 + b.get("dvl_scale", 0.0))
    heading = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    np.testing.assert_allclose(new[:2], nav[:2] + 0.5 * heading @ body, atol=1e-15)
    np.testing.assert_allclose(new[3:5], nav[3:5], atol=1e-15)


# ------------------------------------------------------------------------------------------
# The reference against itself
# ------------------------------------------------------------------------------------------


def test_reference_without_bias_states_or_fixes_is_unchanged():
    """model None, an empty tuple, an all-off dict and fixes of count 0 are the paper's
    filter, exactly (the old call signature's results)."""
    ms = biased_mission(0, steps=60, clutter=0.2)
    base = ref.run_reference(*[ms[k] for k in REF_KEYS], NOISE)
    zero_fix = {"fix": ms["fix"], "fix_std": ms["fix_std"], "fix_count": np.zeros(60, int)}
    for kw in ({"model": ()}, {"model": dict.fromkeys(BIASES, False)}, zero_fix):
        other = ref.run_reference(*[ms[k] for k in REF_KEYS], NOISE, **kw)
        for a, b in zip(base, other, strict=True):
            np.testing.assert_array_equal(a["x"], b["x"])
            np.testing.assert_array_equal(a["P"], b["P"])
            assert a["loglik"] == b["loglik"] and a["landmark_ids"] == b["landmark_ids"]


def test_reference_bias_states_that_cannot_move_are_the_paper_model():
    """Every bias state on with zero initial std and zero walk: the pose and map follow the
    paper's filter (to rounding), the biases stay 0 with zero covariance."""
    ms = biased_mission(1, steps=80, fix_every=15)
    frozen = {k: 0.0 * v if k in BIAS_NOISE else v for k, v in NOISE.items()}
    base = ref.run_reference(
        *[ms[k] for k in REF_KEYS],
        NOISE,
        fix=ms["fix"],
        fix_std=ms["fix_std"],
        fix_count=ms["fix_count"],
    )
    full = ref.run_reference(
        *[ms[k] for k in REF_KEYS],
        frozen,
        model=BIASES,
        fix=ms["fix"],
        fix_std=ms["fix_std"],
        fix_count=ms["fix_count"],
    )
    for a, b in zip(base, full, strict=True):
        keep = np.r_[0:5, 9 : len(b["x"])]
        assert np.all(b["x"][5:9] == 0) and np.all(b["P"][5:9] == 0)
        np.testing.assert_allclose(b["x"][keep], a["x"], rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(b["P"][np.ix_(keep, keep)], a["P"], rtol=1e-10, atol=1e-14)
        assert b["loglik"] == pytest.approx(a["loglik"], rel=1e-11, abs=1e-11)


def test_reference_fix_is_a_linear_position_update():
    """One step that is only a fix: the textbook Kalman update of [x, y], its NIS and loglik."""
    P0 = np.diag([4.0, 1.0, 0.01, 0.1, 0.1])
    P0[0, 1] = P0[1, 0] = 0.5
    z, std, count = np.array([1.0, -2.0]), 1.5, 3
    out = ref.run_reference(
        np.zeros(5),
        P0,
        [0.0],
        [[0, 0, 0]],
        [0.0],
        [0],
        [[0, 0]],
        [0],
        np.zeros((1, 0)),
        np.zeros((1, 0)),
        np.zeros((1, 0), int),
        np.zeros((1, 0), bool),
        NOISE,
        fix=[z],
        fix_std=[std],
        fix_count=[count],
    )[0]
    S = P0[:2, :2] + np.eye(2) * std**2 / count
    K = P0[:, :2] @ np.linalg.inv(S)
    np.testing.assert_allclose(out["x"], K @ z, atol=1e-14)
    np.testing.assert_allclose(out["P"], P0 - K @ S @ K.T, atol=1e-14)
    nis = z @ np.linalg.solve(S, z)
    assert out["nis_fix"] == pytest.approx(nis, rel=1e-13)
    ll = -0.5 * (nis + np.log(np.linalg.det(2 * np.pi * S)))
    assert out["loglik"] == pytest.approx(ll, rel=1e-13)


def test_reference_bias_estimates_head_for_the_truth():
    """On a mission with fixes every bias estimate ends within 3 sigma of the simulated truth
    (and much closer than its prior std): the model's signs agree with the simulator's."""
    ms = biased_mission(2, steps=T, fix_every=10)
    last = run_ref(ms, BIASES)[-1]
    for i, name in enumerate(BIASES):
        est, std = last["x"][5 + i], np.sqrt(last["P"][5 + i, 5 + i])
        assert abs(est - TRUE_BIAS[name]) < 3 * std, (name, est, std)
        assert std < 0.5 * BIAS_NOISE[f"{name}_std"], (name, std)
    # without the bias states the same data leave a heading error of about b_c
    plain = run_ref(ms)[-1]
    assert abs(wrap(plain["x"][2] - ms["poses"][-1, 2])) > 0.5 * TRUE_BIAS["compass_bias"]
    assert abs(wrap(last["x"][2] - ms["poses"][-1, 2])) < 0.02


# ------------------------------------------------------------------------------------------
# jaxslam against the reference
# ------------------------------------------------------------------------------------------


def to_inputs(ms, fixes=True):
    return missions.to_inputs(ms, fixes=fixes)


def nav_model(names):
    return NavModel(**{name: name in names for name in BIASES})


def run_jax(ms, names, association="known", fixes=True, params=PARAMS):
    model = nav_model(names)
    belief0 = F.init_belief(
        ms["x0"], np.sqrt(np.diag(ms["P0"])), N_MAX, model=model, noise=params.noise
    )
    options = FilterOptions(association=association, model=model)
    return F.run_filter(params, belief0, to_inputs(ms, fixes), options)


def assert_matches(final, out, refs, names):
    nd = 5 + len(names)
    last = refs[-1]
    n_lm = len(last["landmark_ids"])
    n = nd + 2 * n_lm
    mean, cov, active = (np.asarray(a) for a in (final.mean, final.cov, final.active))
    assert n_lm >= 4  # the map really grows
    assert mean.shape[0] == nd + 2 * N_MAX
    assert active.sum() == n_lm and active[:n_lm].all()
    np.testing.assert_array_equal(np.asarray(final.label)[:n_lm], last["landmark_ids"])
    np.testing.assert_allclose(mean[:n], last["x"], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(cov[:n, :n], last["P"], rtol=TOL, atol=TOL)
    assert np.all(mean[n:] == 0) and np.all(cov[n:] == 0) and np.all(cov[:, n:] == 0)
    stacked = {key: np.array([r[key] for r in refs]) for key in ("loglik", "nis_fix")}
    stacked |= {key: np.array([r[key] for r in refs]) for key in ("nis_compass", "nis_dvl")}
    x = np.array([r["x"][:nd] for r in refs])
    P = np.array([r["P"][:nd, :nd] for r in refs])
    got = {
        "pose": (out.pose, x[:, :5]),
        "pose_cov": (out.pose_cov, P[:, :5, :5]),
        "bias": (out.bias, x[:, 5:]),
        "bias_cov": (out.bias_cov, P[:, 5:, 5:]),
        **{key: (getattr(out, key), value) for key, value in stacked.items()},
    }
    for key, (a, b) in got.items():
        np.testing.assert_allclose(np.asarray(a), b, rtol=TOL, atol=TOL, err_msg=key)
    n_map = np.array([len(r["landmark_ids"]) for r in refs])
    np.testing.assert_array_equal(np.asarray(out.n_landmarks), n_map)
    np.testing.assert_array_equal(np.asarray(out.dof_fix), 2 * (stacked["nis_fix"] > 0))
    assert int(final.status) == 0


CASES = [(), *((name,) for name in BIASES), BIASES]


@pytest.mark.parametrize("names", CASES, ids=lambda c: "+".join(c) or "off")
def test_filter_matches_reference_known_association(names):
    """Each bias state alone, all together and none, with and without fixes."""
    ms = biased_mission(3, clutter=0.15, fix_every=12)
    assert ms["fix_count"].max() == 2 and np.any(ms["sonar_valid"] & (ms["sonar_id"] < 0))
    for fixes in (True, False):
        final, out = run_jax(ms, names, fixes=fixes)
        assert_matches(final, out, run_ref(ms, names, fixes=fixes), names)
    if not names:  # fixes of count 0 (whatever their values) change nothing, bit for bit
        zero = dict(ms, fix_count=np.zeros(T, int), fix=ms["fix"] + 1e3)
        a, b = run_jax(ms, names, fixes=False), run_jax(zero, names)
        for x, y in zip(a, b, strict=True):
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


@pytest.mark.parametrize("names", [(), BIASES], ids=["off", "all"])
def test_filter_matches_reference_icnn(names):
    """ICNN on a clean mission of well-separated landmarks makes the known associations, and
    the filter then follows the reference (known association) to 1e-9. (The paper's model on
    biased sensors does not: its heading drifts and it starts duplicate landmarks; it gets
    unbiased sensors here.)"""
    bias = None if names else dict.fromkeys(BIASES, 0.0)
    ms = biased_mission(4, fix_every=20, bias=bias)
    lms = ms["landmarks"]
    sep = np.hypot(*(lms[:, None] - lms[None]).transpose(2, 0, 1))
    assert sep[~np.eye(len(lms), dtype=bool)].min() > 6.0
    final, out = run_jax(ms, names, association="icnn")
    kinds = np.asarray(out.assoc_kind)
    fused = kinds == Assoc.FUSED
    assert fused.sum() > 100
    assert np.all(kinds[ms["sonar_valid"]] != Assoc.REJECTED)
    np.testing.assert_array_equal(
        np.asarray(final.label)[np.asarray(out.assoc_slot)[fused]], ms["sonar_id"][fused]
    )
    assert_matches(final, out, run_ref(ms, names), names)


def test_filter_nav_gate_with_bias_states_matches_reference():
    """The compass/DVL outlier gate uses the bias-aware readings and Jacobians."""
    ms = biased_mission(5, fix_every=12)
    ms["compass"][50:200:9] += 0.5
    ms["dvl"][40:200:11] += [0.8, -0.5]
    prob = 1.0 - 1e-6
    params = PARAMS._replace(nav_gate_prob=jnp.asarray(prob))
    final, out = run_jax(ms, BIASES, params=params)
    refs = run_ref(ms, BIASES, nav_gate_prob=prob, nav_gate_streak=FilterOptions().nav_gate_streak)
    assert_matches(final, out, refs, BIASES)
    spiked = np.zeros(T, bool)
    spiked[50:200:9] = True
    spiked &= ms["compass_count"] > 0
    assert spiked.sum() >= 8
    assert np.all(np.asarray(out.dof_compass)[spiked] == 0)  # every compass spike rejected
    spiked = np.zeros(T, bool)
    spiked[40:200:11] = True
    spiked &= ms["dvl_count"] > 0
    assert spiked.sum() >= 4
    assert np.all(np.asarray(out.dof_dvl)[spiked] == 0)  # every DVL spike rejected
    taken = (ms["compass_count"] > 0) & ~np.isin(np.arange(T), np.r_[50:200:9])
    assert np.all(np.asarray(out.dof_compass)[taken] == 1)  # and the good readings taken


def test_vmapped_batch_mixing_missions_with_and_without_fixes():
    """jit(vmap(run_filter)) over a mission with fixes and one without: each lane is its own
    mission's reference run."""
    ms = [biased_mission(6, fix_every=8), biased_mission(7)]
    assert ms[0]["fix_count"].sum() > 0 and ms[1]["fix_count"].sum() == 0
    model = nav_model(BIASES)
    belief0 = F.init_belief(
        ms[0]["x0"], np.sqrt(np.diag(P0_POSE)), N_MAX, model=model, noise=PARAMS.noise
    )
    inputs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[to_inputs(x) for x in ms])
    options = FilterOptions(association="known", model=model)
    final, out = jax.jit(jax.vmap(lambda inp: F.run_filter(PARAMS, belief0, inp, options)))(inputs)
    for i in range(2):
        refs = run_ref(dict(ms[i], x0=ms[0]["x0"]), BIASES)
        lane = jax.tree_util.tree_map(lambda a, i=i: a[i], (final, out))
        assert_matches(*lane, refs, BIASES)
