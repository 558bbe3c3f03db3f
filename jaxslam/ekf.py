"""Functional EKF-SLAM: pure step kernels and one ``lax.scan`` driver (:func:`run_filter`).

Belief layout: ``mean = [x, y, phi, vx, vy, b..., m1x, m1y, ..., mNx, mNy]``: the pose, the
bias states that ``FilterOptions.model`` enables (:class:`jaxslam.contracts.NavModel`, in the
order of ``BIAS_STATES``; none by default: the paper's model), together the navigation block of
``nav_dim = 5 + n_bias`` entries, then the landmark slots, of fixed capacity
``n = nav_dim + 2 * N_max``, with an ``active`` mask over landmark slots. Rows and columns of
inactive slots are kept exactly zero, which is what lets every update skip them at no extra cost.

Costs: :func:`predict` is O(n) (navigation block and its cross-covariances with the map only);
the navigation, position-fix and sonar updates are O(n^2) (thin, sparse Jacobians; one write of
P per update); landmark initialisation is O(n).

Typical use::

    params = default_params()
    belief0 = init_belief(initial_pose, initial_std, n_max=64)
    final, out = run_filter(params, belief0, inputs)      # jitted; vmap/grad compose
    final, out = run_filter(params, belief0, inputs, FilterOptions(association="jcbb"))

Every setting that changes the compiled program is a field of one frozen, hashable
:class:`FilterOptions` (the driver's single static argument); an observe hook
(:class:`Observe`) decides what the scan keeps per step.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxslam import loop_closure, models, small_linalg
from jaxslam.association import JointModel, Returns, associate, chi2_2dof, gate
from jaxslam.contracts import JACOBIANS as JACOBIANS
from jaxslam.contracts import (
    RESULT_MEANINGS,
    RESULTS,
    Assoc,
    FilterError,
    FilterOptions,
    NavModel,
    StepInputs,
    StepOutputs,
    refuse_unknown_keywords,
)
from jaxslam.defaults import ASSOCIATION as _A
from jaxslam.defaults import BIAS_NOISE as _BN
from jaxslam.defaults import FILTER as _F
from jaxslam.defaults import MOTION as _MOTION
from jaxslam.defaults import NOISE as _N
from jaxslam.defaults import SONAR as _SONAR
from jaxslam.defaults import SONAR_ITERATIONS as _SONAR_ITERATIONS

# ---------------------------------------------------------------------------------------------
# Pytrees


class NoiseParams(NamedTuple):
    """Standard deviations of the noise of eqs. (2)-(4). Process sigmas are per sqrt(second)."""

    q_xy: Float[Array, " 2"]  # Q^N: position random walk [m / sqrt(s)]
    q_phi: Float[Array, ""]  # Q^L heading [rad / sqrt(s)]
    q_v: Float[Array, " 2"]  # Q^L body velocities [m/s / sqrt(s)]
    r_range: Float[Array, ""]  # R^N [m]
    r_bearing: Float[Array, ""]  # R^N [rad]
    r_heading: Float[Array, ""]  # R^L compass [rad]
    r_vel: Float[Array, " 2"]  # R^L DVL [m/s]
    # The bias states' (FilterOptions.model; read only where enabled): initial standard
    # deviations and random-walk densities (jaxslam.defaults.BIAS_NOISE).
    gyro_bias_std: Float[Array, ""] = _BN["gyro_bias_std"]  # [rad/s]
    gyro_bias_walk: Float[Array, ""] = _BN["gyro_bias_walk"]  # [rad/s / sqrt(s)]
    compass_bias_std: Float[Array, ""] = _BN["compass_bias_std"]  # [rad]
    compass_bias_walk: Float[Array, ""] = _BN["compass_bias_walk"]  # [rad / sqrt(s)]
    dvl_scale_std: Float[Array, ""] = _BN["dvl_scale_std"]  # [1]
    dvl_scale_walk: Float[Array, ""] = _BN["dvl_scale_walk"]  # [1 / sqrt(s)]
    dvl_misalignment_std: Float[Array, ""] = _BN["dvl_misalignment_std"]  # [rad]
    # Degrees of freedom of the Student-t sonar returns (read only with
    # FilterOptions(sonar_model="student_t"); inf: Gaussian). r_range and r_bearing are then
    # the t's scale, not its standard deviation.
    sonar_dof: Float[Array, ""] = _SONAR["sonar_dof"]
    # Heading noise that grows with the angle turned [rad / sqrt(rad)] (wheel slip in turns):
    # the heading's variance grows by heading_turn_std^2 |w| dt on top of q_phi^2 dt (w: the
    # measured yaw rate); 0: the paper's model (jaxslam.models.process_noise_cov).
    heading_turn_std: Float[Array, ""] = _MOTION["heading_turn_std"]


class FilterParams(NamedTuple):
    """Everything the filter reads that may be traced (swept, tuned, differentiated): a pytree
    of floating leaves only, so ``jax.grad`` with respect to it works. The integer settings
    (``max_nodes``, ``nav_gate_streak``) are fields of :class:`FilterOptions`, the static
    argument of :func:`run_filter`, :func:`step` and :func:`gated_step`."""

    noise: NoiseParams
    gate_prob: Float[Array, ""]  # fuse a return when D^2 < chi2_2(gate_prob)
    new_landmark_prob: Float[Array, ""]  # start a landmark when D^2 > chi2_2(this) for all
    # A new landmark not re-observed within this many seconds is removed (clutter
    # rejection); 0 keeps every landmark (the paper). Defaults: jaxslam.defaults.
    tentative_window: Float[Array, ""] = _A["tentative_window"]
    # Compass and DVL outlier gate: a sensor's reading is skipped (and counted) when its
    # marginal NIS exceeds chi2_dof(nav_gate_prob); 1.0 (the default) switches the gate off.
    # 1 - 1e-6 rejects 1 good reading in 10^6 and any spike beyond ~4.9 sigma of the predicted
    # spread, but only where the noise model is consistent: on real logs whose sensors are
    # noisier than their sigmas say (the St Pere DVL: NIS 15 per dof) it rejects good readings
    # and the track drifts, so it is off unless asked for.
    # After ``nav_gate_streak`` (a field of FilterOptions) consecutive readings
    # of a sensor fail the gate, its readings are taken whatever their NIS until one passes
    # again: a run of "outliers" means the estimate, not the sensor, has moved (e.g. a speed
    # step the prediction missed), and rejecting them would lock the filter out.
    nav_gate_prob: Float[Array, ""] = _A["nav_gate_prob"]


# Defaults of the static settings (fields of FilterOptions).
MAX_NODES = _A["max_nodes"]  # JCBB: hypotheses evaluated per step at most
NAV_GATE_STREAK = _A["nav_gate_streak"]  # consecutive nav-gate rejections, then taken


class Counters(NamedTuple):
    """Cumulative counts over a run."""

    fused: Int[Array, ""]
    new: Int[Array, ""]
    rejected: Int[Array, ""]
    invalid: Int[Array, ""]  # non-finite readings skipped (sonar, compass, DVL, fixes)
    landmark_overflow: Int[Array, ""]
    return_overflow: Int[Array, ""]
    failed_updates: Int[Array, ""]
    removed: Int[Array, ""]  # tentative landmarks removed (not re-observed in time)
    search_truncated: Int[Array, ""]  # steps where JCBB hit its work bound
    nav_rejected: Int[Array, ""]  # compass / DVL readings rejected by the nav gate


class Belief(NamedTuple):
    """The filter's state: mean and covariance of the navigation block (pose and bias states)
    and the landmark slots, the slots' masks, ids and first sightings, its counters and status
    bits (see the module docstring)."""

    mean: Float[Array, " n"]
    cov: Float[Array, "n n"]
    active: Bool[Array, " N"]
    label: Int[Array, " N"]  # true id of the return that started the slot (scoring only; -1)
    uid: Int[Array, " N"]  # landmark number in order of creation (unique over a run; -1 free)
    first_seen_t: Float[Array, " N"]
    first_seen_pose: Float[Array, "N 3"]
    obs_count: Int[Array, " N"]
    t: Float[Array, ""]  # time since the start of the run [s]
    status: Int[Array, ""]  # RESULTS bits
    counts: Counters
    nav_streak: Int[Array, " 2"]  # consecutive nav-gate rejections (compass, DVL)
    # First estimates (FEJ-EKF, Huang et al. 2008), used only with jacobians="fej": the
    # pose predicted at the last real step, x(k|k-1), and each landmark's initial position.
    prior_pose: Float[Array, " 5"]
    first_landmarks: Float[Array, "N 2"]

    @property
    def n_max(self) -> int:
        """The landmark capacity N_max."""
        return self.active.shape[-1]

    @property
    def nav_dim(self) -> int:
        """The size of the navigation block (pose and bias states): the index of the first
        landmark coordinate (static, from the shapes)."""
        return self.mean.shape[-1] - 2 * self.n_max

    @property
    def pose(self) -> Float[Array, " 5"]:
        """The vehicle's state ``[x, y, phi, vx, vy]``."""
        return self.mean[..., : models.POSE_DIM]

    @property
    def bias(self) -> Float[Array, " B"]:
        """The bias states (in the order of the model's ``biases``; empty when none)."""
        return self.mean[..., models.POSE_DIM : self.nav_dim]

    @property
    def landmarks(self) -> Float[Array, "N 2"]:
        """The landmark slots' positions (inactive slots are zero)."""
        return self.mean[..., self.nav_dim :].reshape(*self.mean.shape[:-1], self.n_max, 2)


# ---------------------------------------------------------------------------------------------
# Construction


def _default_float():
    """JAX's default floating dtype (float64 with x64 on, else float32)."""
    return jnp.asarray(1.0).dtype


def default_noise(dtype=None) -> NoiseParams:
    """Noise levels matching the simulator's nominal sensors (see ``jaxslam.sim``); the values
    are :data:`jaxslam.defaults.NOISE`, as in the run config."""
    f = partial(jnp.asarray, dtype=dtype or jnp.asarray(1.0).dtype)
    values = {**_N, **_BN, "sonar_dof": _SONAR["sonar_dof"], **_MOTION}
    return NoiseParams(**{k: f(v) for k, v in values.items()})


def default_params(dtype=None) -> FilterParams:
    """The defaults of :data:`jaxslam.defaults.ASSOCIATION` (the run config's): among them a
    15 s ``tentative_window``; ``._replace(tentative_window=0.0)`` gives the paper's filter."""
    f = partial(jnp.asarray, dtype=dtype or jnp.asarray(1.0).dtype)
    return FilterParams(
        default_noise(dtype),
        gate_prob=f(_A["gate_prob"]),
        new_landmark_prob=f(_A["new_landmark_prob"]),
        tentative_window=f(_A["tentative_window"]),
        nav_gate_prob=f(_A["nav_gate_prob"]),
    )


PAPER_MODEL = NavModel()  # no bias states: the paper's eqs. (2)-(4)

# NoiseParams fields of each bias state: (initial standard deviation, random-walk density or
# None for a constant)
BIAS_NOISE_FIELDS = {
    "gyro_bias": ("gyro_bias_std", "gyro_bias_walk"),
    "compass_bias": ("compass_bias_std", "compass_bias_walk"),
    "dvl_scale": ("dvl_scale_std", "dvl_scale_walk"),
    "dvl_misalignment": ("dvl_misalignment_std", None),
}


def bias_noise(noise: NoiseParams, model: NavModel, dtype) -> tuple[Array, Array]:
    """The initial standard deviations and random-walk densities of ``model``'s bias states
    (``(B,)`` each, in state order; a constant state's density is 0)."""

    def value(field):
        return jnp.zeros((), dtype) if field is None else jnp.asarray(getattr(noise, field), dtype)

    std = [value(BIAS_NOISE_FIELDS[b][0]) for b in model.biases]
    walk = [value(BIAS_NOISE_FIELDS[b][1]) for b in model.biases]
    return jnp.stack(std) if std else jnp.zeros(0, dtype), (
        jnp.stack(walk) if walk else jnp.zeros(0, dtype)
    )


def process_noise(
    noise: NoiseParams, control: Float[Array, " 3"], dt: Float[Array, ""], walk
) -> Float[Array, "D D"]:
    """The process noise Q of one prediction (:func:`jaxslam.models.process_noise_cov`): the
    navigation sigmas, the heading noise of the measured yaw rate ``control[2]``
    (``heading_turn_std``) and the bias states' random walks ``walk`` (None: none)."""
    return models.process_noise_cov(
        noise.q_xy, noise.q_phi, noise.q_v, dt, walk, noise.heading_turn_std, control[2]
    )


def init_belief(
    initial_pose: Float[Array, " 5"],
    initial_std: Float[Array, " 5"],
    n_max: int,
    dtype=None,
    *,
    model: NavModel = PAPER_MODEL,
    noise: NoiseParams | None = None,
) -> Belief:
    """A belief with no landmarks. ``initial_pose`` is ``[x, y, phi, vx, vy]`` (or the first 3).

    The belief is floating: ``dtype``, else that of ``initial_pose`` when it is floating, else
    JAX's default float (Python ints give a float belief). ``n_max`` (landmark slots) is a
    positive Python int. ``model`` (a :class:`NavModel`, the run's ``FilterOptions.model``)
    adds its bias states after the pose, each with mean 0 and the initial standard deviation
    of ``noise`` (its ``*_std`` fields; default :func:`default_noise`), uncorrelated with the
    pose: traced values, so a gradient reaches them. One belief only: map over a batch of
    initial states with ``jax.vmap``."""
    if isinstance(n_max, bool) or not isinstance(n_max, int | np.integer):
        raise TypeError(f"n_max must be a positive int (landmark slots), got {n_max!r}")
    if n_max < 1:
        raise ValueError(f"n_max must be at least 1 (landmark slots), got {n_max}")
    n_max = int(n_max)
    pose = jnp.asarray(initial_pose)
    if dtype is None:
        dtype = pose.dtype if jnp.issubdtype(pose.dtype, jnp.floating) else _default_float()
    pose = pose.astype(dtype)
    std = jnp.asarray(initial_std).astype(dtype)
    for name, a in (("initial_pose", pose), ("initial_std", std)):
        if a.shape not in ((3,), (5,)):
            hint = " (a batch? map over it with jax.vmap)" if a.ndim > 1 else ""
            raise ValueError(f"{name} must have 3 or 5 entries, got shape {a.shape}{hint}")
    if pose.shape == (3,):
        pose = jnp.concatenate([pose, jnp.zeros(2, dtype)])
    if std.shape == (3,):
        std = jnp.concatenate([std, jnp.zeros(2, dtype)])
    if not isinstance(model, NavModel):
        raise TypeError(f"model must be a jaxslam.NavModel, got {model!r}")
    nav_dim = model.nav_dim
    n = nav_dim + 2 * n_max
    mean = jnp.zeros(n, dtype).at[:5].set(pose)
    cov = jnp.zeros((n, n), dtype).at[:5, :5].set(jnp.diag(std * std))
    if model.n_bias:
        if noise is None:
            noise = default_noise(dtype)
        _check_type("noise", noise, NoiseParams)
        bias_std, _ = bias_noise(noise, model, dtype)
        cov = cov.at[5:nav_dim, 5:nav_dim].set(jnp.diag(bias_std * bias_std))
    zero = jnp.zeros((), jnp.int32)
    return Belief(
        mean=mean,
        cov=cov,
        active=jnp.zeros(n_max, bool),
        label=jnp.full(n_max, -1, jnp.int32),
        uid=jnp.full(n_max, -1, jnp.int32),
        first_seen_t=jnp.zeros(n_max, dtype),
        first_seen_pose=jnp.zeros((n_max, 3), dtype),
        obs_count=jnp.zeros(n_max, jnp.int32),
        t=jnp.zeros((), dtype),
        status=zero,
        counts=Counters(*([zero] * len(Counters._fields))),
        nav_streak=jnp.zeros(2, jnp.int32),
        prior_pose=pose,
        first_landmarks=jnp.zeros((n_max, 2), dtype),
    )


# ---------------------------------------------------------------------------------------------
# Kernels


def _wrap_heading(mean: Array) -> Array:
    return mean.at[2].set(models.wrap_angle(mean[2]))


def _nav_dim(belief: Belief, model: NavModel) -> int:
    """The belief's navigation block size, checked against ``model`` (static shapes)."""
    if not isinstance(model, NavModel):
        raise TypeError(f"model must be a jaxslam.NavModel, got {model!r}")
    nd = belief.nav_dim
    if nd != model.nav_dim:
        raise ValueError(
            f"the belief's navigation block has {nd} entries but the model "
            f"{model.biases or '(no bias states)'} has {model.nav_dim}: build the belief with "
            "init_belief(..., model=options.model)"
        )
    return nd


def predict(
    noise: NoiseParams,
    belief: Belief,
    control: Array,
    dt: Array,
    *,
    jacobians: str = _F["jacobians"],
    model: NavModel = PAPER_MODEL,
) -> Belief:
    """Eq. (2): propagate the navigation block (the pose, and the bias states of ``model``:
    the gyro bias corrects the yaw rate, every bias is a random walk, see
    :func:`jaxslam.models.nav_motion`); touches the navigation block and its
    cross-covariances with the map only.

    ``jacobians="fej"`` takes the heading column of the position rows from the first
    estimates, ``J (p(k+1|k) - p(k|k-1))`` with J the 90-degree rotation, instead of
    ``J (p(k+1|k) - p(k|k))``: so the products of the Jacobians keep the direction of a
    global rotation unobservable, as it is (Huang, Mourikis and Roumeliotis 2008).
    """
    nd = _nav_dim(belief, model)
    if model.n_bias:
        nav = belief.mean[:nd]
        f = models.nav_motion_jacobian(nav, control, dt, model)
        new_nav = models.nav_motion(nav, control, dt, model)
        new_pose = new_nav[:5]
        _, walk = bias_noise(noise, model, belief.mean.dtype)
    else:  # the paper's model: today's program
        pose = belief.mean[:5]
        f = models.motion_jacobian(pose, control, dt)
        new_pose = new_nav = models.motion(pose, control, dt)
        walk = None
    if jacobians == "fej":
        d = new_pose[0:2] - belief.prior_pose[0:2]
        fej_col = jnp.stack([-d[1], d[0]])
        # a padding step (dt = 0) stays the identity
        f = f.at[0:2, 2].set(jnp.where(dt > 0, fej_col, f[0:2, 2]))
    q = process_noise(noise, control, dt, walk)
    cov = belief.cov
    p_pp = f @ cov[:nd, :nd] @ f.T + q
    p_pm = f @ cov[:nd, nd:]
    # The nav rows in one write, then the nav columns below them: XLA keeps both in place
    # (O(n)). Writing the [:5, :5], [:5, 5:] and [5:, :5] blocks separately made it copy P
    # several times a step (measured 300 us against 6 us at n = 517).
    rows = jnp.concatenate([0.5 * (p_pp + p_pp.T), p_pm], axis=1)
    cov = cov.at[:nd, :].set(rows).at[nd:, :nd].set(p_pm.T)
    mean = _wrap_heading(belief.mean.at[:nd].set(new_nav))
    # padding steps (dt = 0) keep the last real prediction as the first estimate
    prior = jnp.where(dt > 0, mean[:5], belief.prior_pose)
    return belief._replace(mean=mean, cov=cov, t=belief.t + dt, prior_pose=prior)


class _Update(NamedTuple):
    mean: Array
    cov: Array
    nis: Array
    logdet: Array
    ok: Array


def sparse_joseph_update(
    mean: Float[Array, " n"],
    cov: Float[Array, "n n"],
    h_val: Float[Array, "R C"],
    h_idx: Int[Array, "R C"],
    innovation: Float[Array, " R"],
    r_diag: Float[Array, " R"],
    mask: Bool[Array, " R"],
) -> _Update:
    """Joint EKF update with a sparse Jacobian given row-wise as (values, column indices).

    Row r of H is ``sum_c h_val[r, c] * e_{h_idx[r, c]}``. Masked rows are neutralised exactly
    (zero Jacobian row, zero innovation, unit noise), so shapes stay fixed. The covariance uses
    the Joseph form written with thin factors, ``P - K W - W'K' + K S K'`` with ``W = H P``,
    as ``P - B - B'`` with ``B = K (W - S K'/2)``: symmetric by construction, one O(R n^2)
    product, never an n x n inverse. If S is not positive definite the update is skipped.
    """
    h_val = jnp.where(mask[:, None], h_val, 0.0)
    innovation = jnp.where(mask, innovation, 0.0)
    r_diag = jnp.where(mask, r_diag, 1.0)
    w = jnp.einsum("rc,rcn->rn", h_val, cov[h_idx])  # H P, gathering only the touched rows
    s = jnp.einsum("rsc,sc->rs", w[:, h_idx], h_val) + jnp.diag(r_diag)
    s = 0.5 * (s + s.T)
    chol = small_linalg.cholesky(s)
    # A failed factorisation (S not positive definite, or non-finite) turns into an exact
    # no-op by zeroing W before the solve. The flag touches only R x R and R x n arrays that
    # the solve materialises anyway: fused into the n x n write, XLA would recompute it per
    # element (measured 30x slower at n = 517). With a finite P, a finite factor implies a
    # finite gain.
    ok = jnp.all(jnp.isfinite(chol))
    eye = jnp.eye(s.shape[0], dtype=s.dtype)
    w = jnp.where(ok, w, 0.0)
    kt = small_linalg.cho_solve(jnp.where(ok, chol, eye), w)  # K' = S^-1 H P
    a = w - 0.5 * (jnp.where(ok, s, eye) @ kt)
    new_cov = symmetric_rank_update(cov, kt, a)
    new_mean = _wrap_heading(mean + kt.T @ jnp.where(ok, innovation, 0.0))
    white = small_linalg.forward_substitution(chol, innovation[:, None])[:, 0]
    logdet = 2.0 * jnp.sum(jnp.log(jnp.abs(jnp.diag(chol))))
    return _Update(new_mean, new_cov, jnp.sum(white * white), logdet, ok)


def symmetric_rank_update(
    cov: Float[Array, "n n"], u: Float[Array, "R n"], v: Float[Array, "R n"]
) -> Float[Array, "n n"]:
    """``cov - u'v - v'u``, symmetric by construction, in a single pass over ``cov``.

    Written as a sum of R outer products (R is a static row count), which XLA fuses into one
    elementwise loop that reads and writes ``cov`` in place. The equivalent ``b = u.T @ v``
    materializes an n x n temporary that doubles the working set: measured on a 2-core CPU at
    n = 357, 250-300 us against 85 us a step.
    """
    # The barrier materializes u and v first; fused into the n x n loop, XLA would recompute
    # them (gathers, selects) per element.
    u, v = jax.lax.optimization_barrier((u, v))
    out = cov
    for r in range(u.shape[0]):  # static rank, unrolled at trace time: one fused loop
        # one bracket per term: its (i, j) and (j, i) entries round identically
        out = out - (u[r][:, None] * v[r][None, :] + v[r][:, None] * u[r][None, :])
    return out


def _apply(belief: Belief, upd: _Update, any_rows: Array):
    """Accept an update if it is finite; otherwise keep the last good belief and flag it.

    Returns (belief, nis, logdet, applied); a skipped update contributes nothing.
    """
    accept = upd.ok
    mean = jnp.where(accept, upd.mean, belief.mean)
    cov = upd.cov  # already unchanged when not accepted
    failed = any_rows & ~accept
    status = belief.status | jnp.where(failed, RESULTS.UPDATE_FAILED, 0).astype(jnp.int32)
    counts = belief.counts._replace(failed_updates=belief.counts.failed_updates + failed)
    nis = jnp.where(accept, upd.nis, 0.0)
    logdet = jnp.where(accept, upd.logdet, 0.0)
    applied = any_rows & accept
    return belief._replace(mean=mean, cov=cov, status=status, counts=counts), nis, logdet, applied


def _gaussian_loglik(nis: Array, logdet: Array, dof: Array) -> Array:
    return -0.5 * (nis + logdet + dof * jnp.log(2 * jnp.pi))


def _maybe_update(any_rows, belief, h_val, h_idx, innovation, r_diag, mask) -> _Update:
    """The update when any row is present; a branch skips the O(n^2) work otherwise."""
    return jax.lax.cond(
        any_rows,
        lambda: sparse_joseph_update(
            belief.mean, belief.cov, h_val, h_idx, innovation, r_diag, mask
        ),
        lambda: _skipped(belief.mean, belief.cov),
    )


def _skipped(mean, cov) -> _Update:
    zero = jnp.zeros((), mean.dtype)
    return _Update(mean, cov, zero, zero, jnp.asarray(True))


def chi2_quantile_1_2(prob: Array, dof: Array) -> Array:
    """The chi-square quantile for 1 or 2 degrees of freedom (``prob = 1`` gives inf)."""
    one = jax.scipy.special.ndtri(0.5 * (1.0 + prob)) ** 2
    return jnp.where(dof >= 2, chi2_2dof(prob), one)


def _nav_gate(cov_nav, r_diag, innovation, mask, prob):
    """Marginal NIS of the compass row and of the DVL rows, and which rows pass the gate.

    ``cov_nav`` is H P H' of eq. (4): with the paper's model H selects ``[phi, vx, vy]`` and it
    is the 3 x 3 block of P; S adds R, and each sensor's NIS is a scalar or 2 x 2 solve.
    Absent rows are neutralised (unit S, zero innovation).
    """
    s = cov_nav + jnp.diag(r_diag)
    nu = jnp.where(mask, innovation, 0.0)
    nis_c = jnp.where(mask[0], nu[0] ** 2 / jnp.where(mask[0], s[0, 0], 1.0), 0.0)
    both = mask[1:, None] & mask[None, 1:]
    sv = jnp.where(both, s[1:, 1:], jnp.eye(2, dtype=s.dtype))
    det = sv[0, 0] * sv[1, 1] - sv[0, 1] * sv[1, 0]
    v0, v1 = nu[1], nu[2]
    nis_v = (sv[1, 1] * v0 * v0 - 2.0 * sv[0, 1] * v0 * v1 + sv[0, 0] * v1 * v1) / det
    dof_v = jnp.sum(mask[1:])
    # NaN (e.g. zero noise and zero variance) is let through: the update then flags it
    ok_c = ~(nis_c > chi2_quantile_1_2(prob, 1))
    ok_v = ~(nis_v > chi2_quantile_1_2(prob, dof_v))
    return jnp.stack([ok_c, ok_v]), nis_c, jnp.where(dof_v > 0, nis_v, 0.0)


def update_nav(
    noise: NoiseParams,
    belief: Belief,
    compass: Array,
    compass_count: Array,
    dvl: Array,
    dvl_count: Array,
    gate_prob: Array | float = 1.0,
    gate_streak: Array | int = 5,
    model: NavModel = PAPER_MODEL,
) -> tuple[Belief, Array, Array, Array, Array]:
    """Eq. (4) with whatever parts are present and pass the outlier gate (``gate_prob`` and
    ``gate_streak``, see :class:`FilterParams`); returns (belief, nis, dof, loglik,
    per-sensor (nis_compass, nis_dvl, dof_compass, dof_dvl) of the readings fused). With bias
    states in ``model`` the readings are :func:`jaxslam.models.nav_measurement` of the
    navigation block, H its Jacobian (``jax.jacfwd``, dense over the block)."""
    nd = _nav_dim(belief, model)
    z = jnp.concatenate([compass[None], dvl])
    present = jnp.stack([compass_count > 0, dvl_count > 0, dvl_count > 0])
    finite = jnp.isfinite(z)
    mask = present & finite
    invalid = jnp.sum(present[0] & ~finite[0]) + jnp.any(present[1:] & ~finite[1:])
    counts = jnp.maximum(jnp.stack([compass_count, dvl_count, dvl_count]), 1).astype(z.dtype)
    r = jnp.concatenate([noise.r_heading[None], noise.r_vel])
    r_diag = r * r / counts
    z = jnp.where(mask, z, 0.0)
    if model.n_bias:
        nav = belief.mean[:nd]
        h = models.nav_measurement_jacobian(nav, model)  # (3, nav_dim)
        innovation = models.nav_residual(z, models.nav_measurement(nav, model))
        cov_nav = h @ belief.cov[:nd, :nd] @ h.T
        h_idx = jnp.broadcast_to(jnp.arange(nd)[None, :], (3, nd))
        h_val = h.astype(z.dtype)
    else:  # the paper's model: H selects [phi, vx, vy]
        innovation = models.nav_residual(z, models.nav(belief.mean[:5]))
        cov_nav = belief.cov[2:5, 2:5]
        h_idx = jnp.arange(2, 5)[:, None]
        h_val = jnp.ones((3, 1), z.dtype)
    passes, nis_c, nis_v = _nav_gate(cov_nav, r_diag, innovation, mask, gate_prob)
    # a sensor whose last gate_streak readings all failed is taken until one passes again
    taken = passes | (belief.nav_streak >= gate_streak)
    keep = mask & jnp.stack([taken[0], taken[1], taken[1]])
    rejected = (mask[0] & ~keep[0]).astype(jnp.int32) + jnp.any(mask[1:] & ~keep[1:])
    seen = jnp.stack([mask[0], jnp.any(mask[1:])])
    streak = jnp.where(seen, jnp.where(passes, 0, belief.nav_streak + 1), belief.nav_streak)
    belief = belief._replace(nav_streak=streak.astype(jnp.int32))
    mask = keep
    any_rows = jnp.any(mask)
    upd = _maybe_update(any_rows, belief, h_val, h_idx, innovation, r_diag, mask)
    belief, nis, logdet, applied = _apply(belief, upd, any_rows)
    c = belief.counts
    belief = belief._replace(
        counts=c._replace(
            invalid=c.invalid + invalid.astype(jnp.int32),
            nav_rejected=c.nav_rejected + rejected.astype(jnp.int32),
        )
    )
    dof = jnp.where(applied, jnp.sum(mask), 0).astype(jnp.int32)
    dof_c = jnp.where(applied, mask[0], 0).astype(jnp.int32)
    dof_v = jnp.where(applied, jnp.sum(mask[1:]), 0).astype(jnp.int32)
    per_sensor = (jnp.where(dof_c > 0, nis_c, 0.0), jnp.where(dof_v > 0, nis_v, 0.0), dof_c, dof_v)
    loglik = jnp.where(applied, _gaussian_loglik(nis, logdet, dof), 0.0)
    return belief, nis, dof, loglik, per_sensor


def update_fix(
    belief: Belief, fix: Array, fix_std: Array, fix_count: Array
) -> tuple[Belief, Array, Array, Array]:
    """A position fix (GPS at the surface, USBL): ``z = [x, y] + v``, ``R = fix_std**2 /
    fix_count * I`` (the mean of ``fix_count`` fixes), in steps with ``fix_count > 0``; a
    non-finite fix or standard deviation, or one not above 0, is skipped and counted in
    ``counts.invalid``. Returns (belief, nis, dof, loglik) of the fix fused (zeros if none)."""
    present = fix_count > 0
    usable = jnp.all(jnp.isfinite(fix)) & jnp.isfinite(fix_std) & (fix_std > 0)
    mask = jnp.broadcast_to(present & usable, (2,))
    invalid = (present & ~usable).astype(jnp.int32)
    n = jnp.maximum(fix_count, 1).astype(belief.mean.dtype)
    std = jnp.where(usable, fix_std, 1.0)
    r_diag = jnp.broadcast_to(std * std / n, (2,))
    innovation = jnp.where(mask, fix, 0.0) - belief.mean[0:2]
    h_idx = jnp.arange(2)[:, None]
    h_val = jnp.ones((2, 1), belief.mean.dtype)
    any_rows = mask[0]
    upd = _maybe_update(any_rows, belief, h_val, h_idx, innovation, r_diag, mask)
    belief, nis, logdet, applied = _apply(belief, upd, any_rows)
    c = belief.counts
    belief = belief._replace(counts=c._replace(invalid=c.invalid + invalid))
    dof = jnp.where(applied, 2, 0).astype(jnp.int32)
    return belief, nis, dof, jnp.where(applied, _gaussian_loglik(nis, logdet, dof), 0.0)


def update_sonar(
    noise: NoiseParams,
    belief: Belief,
    gating,
    slot: Array,
    fuse: Array,
    z: Array,
    sonar_model: str = "gaussian",
    iterations: int = _SONAR_ITERATIONS,
) -> tuple[Belief, Array, Array, Array]:
    """Eq. (3) for all returns fused this step, jointly; returns (belief, nis, dof, loglik).

    ``sonar_model="student_t"``: each return's noise is a bivariate Student-t of scale
    ``diag(r_range, r_bearing)^2`` and ``noise.sonar_dof`` degrees of freedom. The update is
    the Gaussian one with each return's R divided by a weight from ``iterations``
    variational-Bayes rounds (:func:`student_t_weights`, all in the 2k x 2k innovation space);
    nis and the log-likelihood are those of the unweighted innovation under the t model
    (:func:`student_t_loglik`). With ``sonar_dof`` inf it is the Gaussian update.
    """
    m = z.shape[0]
    s = jnp.clip(slot, 0, belief.n_max - 1)
    h_pose = gating.h_pose[s]  # (M, 2, 3)
    h_lm = gating.h_landmark[s]  # (M, 2, 2)
    h_val = jnp.concatenate([h_pose, h_lm], axis=2).reshape(2 * m, 5)
    lm_cols = belief.nav_dim + 2 * s[:, None] + jnp.arange(2)[None, :]  # (M, 2)
    cols = jnp.concatenate([jnp.broadcast_to(jnp.arange(3)[None, :], (m, 3)), lm_cols], axis=1)
    h_idx = jnp.repeat(cols, 2, axis=0)  # same columns for the range and the bearing row
    innovation = gating.innovation[jnp.arange(m), s].reshape(2 * m)
    r_diag = jnp.tile(jnp.stack([noise.r_range**2, noise.r_bearing**2]), m)
    mask = jnp.repeat(fuse, 2)
    any_rows = jnp.any(fuse)
    if sonar_model == "gaussian":
        upd = _maybe_update(any_rows, belief, h_val, h_idx, innovation, r_diag, mask)
    else:

        def robust():
            a = _innovation_space_cov(belief.cov, h_val, h_idx, mask)
            nu = jnp.where(mask, innovation, 0.0)
            r = jnp.where(mask, r_diag, 1.0)
            w, nis0, logdet0 = student_t_weights(a, nu, r, fuse, noise.sonar_dof, iterations)
            upd = sparse_joseph_update(
                belief.mean, belief.cov, h_val, h_idx, innovation, r_diag / w, mask
            )
            return upd._replace(nis=nis0, logdet=logdet0)

        upd = jax.lax.cond(any_rows, robust, lambda: _skipped(belief.mean, belief.cov))
    belief, nis, logdet, applied = _apply(belief, upd, any_rows)
    dof = jnp.where(applied, 2 * jnp.sum(fuse), 0).astype(jnp.int32)
    if sonar_model == "gaussian":
        loglik = _gaussian_loglik(nis, logdet, dof)
    else:
        loglik = student_t_loglik(nis, logdet, dof, noise.sonar_dof)
    return belief, nis, dof, jnp.where(applied, loglik, 0.0)


def _innovation_space_cov(cov, h_val, h_idx, mask) -> Array:
    """``H P H'`` of a sparse Jacobian (rows ``sum_c h_val[r, c] e_{h_idx[r, c]}``), masked
    rows zero: R x R from an R C x R C gather of P."""
    h = jnp.where(mask[:, None], h_val, 0.0)
    block = cov[h_idx[:, :, None, None], h_idx[None, None, :, :]]  # (R, C, R, C)
    return jnp.einsum("rc,rcsd,sd->rs", h, block, h)


def student_t_weights(
    a: Float[Array, "R R"],
    innovation: Float[Array, " R"],
    r_diag: Float[Array, " R"],
    fuse: Bool[Array, " M"],
    dof: Float[Array, ""],
    iterations: int,
) -> tuple[Float[Array, " R"], Array, Array]:
    """Variational-Bayes weights of Student-t returns (Agamennoni, Nieto and Nebot 2012; Roth,
    Ozkan and Gustafsson 2013), two rows (range, bearing) per return.

    With ``a = H P H'`` and the weights ``w`` (1 to start), each of ``iterations`` rounds
    computes the update with ``R / w`` in the innovation space only: ``S = a + R / w``, the
    posterior residual ``e = nu - a S^-1 nu`` and ``C = a - a S^-1 a`` (= ``H P+ H'``), then
    ``delta_i = e_i' R_i^-1 e_i + tr(R_i^-1 C_ii)`` and ``w_i = (dof + 2) / (dof + delta_i)``
    (1 where dof is inf; 1 for absent returns). Returns the per-row weights and the
    unweighted NIS ``nu' S0^-1 nu`` and ``log det S0``, ``S0 = a + R``. Absent rows must be
    neutralised by the caller (zero ``a`` rows and innovation, unit R).
    """
    m = fuse.shape[0]
    finite = jnp.isfinite(dof)
    d = jnp.where(finite, dof, 1.0)
    s0 = a + jnp.diag(r_diag)
    chol0 = small_linalg.cholesky(0.5 * (s0 + s0.T))
    white = small_linalg.forward_substitution(chol0, innovation[:, None])[:, 0]
    nis0 = jnp.sum(white * white)
    logdet0 = 2.0 * jnp.sum(jnp.log(jnp.abs(jnp.diag(chol0))))
    w = jnp.ones(m, a.dtype)
    for _ in range(iterations):  # static: a fixed number of rounds
        rows = jnp.repeat(w, 2)
        s = a + jnp.diag(r_diag / rows)
        chol = small_linalg.cholesky(0.5 * (s + s.T))
        x = small_linalg.cho_solve(chol, jnp.concatenate([innovation[:, None], a], axis=1))
        e = innovation - a @ x[:, 0]
        c = a - a @ x[:, 1:]
        delta = jnp.sum(((e * e + jnp.diag(c)) / r_diag).reshape(m, 2), axis=1)
        w_new = jnp.where(finite, (d + 2.0) / (d + delta), 1.0)
        # a failed factorisation keeps the last weights (the update then fails on its own)
        w = jnp.where(fuse & jnp.all(jnp.isfinite(w_new)), w_new, jnp.where(fuse, w, 1.0))
    return jnp.repeat(w, 2), nis0, logdet0


def student_t_loglik(nis: Array, logdet: Array, rows: Array, dof: Array) -> Array:
    """Log-density of a ``rows``-dimensional multivariate Student-t innovation of scale S
    (``nis = nu' S^-1 nu``, ``logdet = log det S``) with ``dof`` degrees of freedom; the
    Gaussian's where dof is inf."""
    rows = jnp.asarray(rows, nis.dtype)
    finite = jnp.isfinite(dof)
    d = jnp.where(finite, dof, 1.0)
    lgamma = jax.scipy.special.gammaln
    t = (
        lgamma(0.5 * (d + rows))
        - lgamma(0.5 * d)
        - 0.5 * rows * jnp.log(d * jnp.pi)
        - 0.5 * logdet
        - 0.5 * (d + rows) * jnp.log1p(nis / d)
    )
    return jnp.where(finite, t, _gaussian_loglik(nis, logdet, rows))


def add_landmarks(
    noise: NoiseParams, belief: Belief, z: Array, new: Array, ids: Array
) -> tuple[Belief, Array, Array, Array]:
    """Initialise a landmark for every return flagged ``new`` (inverse sonar model).

    New landmarks take the lowest free slots in return order. Cross-covariances with the
    navigation block (pose and bias states), the map and the other landmarks started in the
    same step are ``Gx P[xy phi, :]``; the own block adds ``Gz R Gz'``. Returns (belief, slot
    per return or -1, overflow mask, mask of returns whose initialisation was not finite and
    was skipped).
    """
    m = z.shape[0]
    n_max = belief.n_max
    n = belief.mean.shape[0]
    pose3 = belief.mean[0:3]
    lm = jax.vmap(models.inverse_sonar, (None, 0))(pose3, z)
    g_x, g_z = jax.vmap(models.inverse_sonar_jacobians, (None, 0))(pose3, z)
    r_n = jnp.diag(jnp.stack([noise.r_range**2, noise.r_bearing**2]))
    cross = jnp.einsum("mip,pn->min", g_x, belief.cov[0:3, :]).reshape(2 * m, n)
    block = jnp.einsum("aip,pq,bjq->aibj", g_x, belief.cov[0:3, 0:3], g_x)
    own = jnp.einsum("mik,kl,mjl->mij", g_z, r_n, g_z)
    # A non-finite initialisation (e.g. a NaN noise level) must not enter the belief.
    finite = (
        jnp.all(jnp.isfinite(lm), axis=1)
        & jnp.all(jnp.isfinite(own), axis=(1, 2))
        & jnp.all(jnp.isfinite(cross.reshape(m, 2 * n)), axis=1)
    )
    failed = new & ~finite
    new = new & finite

    free = jnp.nonzero(~belief.active, size=m, fill_value=n_max)[0]
    rank = jnp.cumsum(new) - 1
    slot = jnp.where(new, free[jnp.clip(rank, 0, m - 1)], n_max)
    overflow = new & (slot >= n_max)
    placed = new & ~overflow
    slot = jnp.where(placed, slot, n_max)  # n_max = out of range: scatters drop it
    rows = jnp.where(
        placed[:, None], belief.nav_dim + 2 * slot[:, None] + jnp.arange(2)[None, :], n
    ).reshape(2 * m)
    block = block + jnp.eye(m, dtype=z.dtype)[:, None, :, None] * own[:, :, None, :]
    block = block.reshape(2 * m, 2 * m)
    block = 0.5 * (block + block.T)

    def write(mean, cov):
        cov = cov.at[rows, :].set(cross, mode="drop")
        cov = cov.at[:, rows].set(cross.T, mode="drop")
        cov = cov.at[rows[:, None], rows[None, :]].set(block, mode="drop")
        return mean.at[rows].set(lm.reshape(2 * m), mode="drop"), cov

    # Even with every index dropped the scatters cost a pass over P (measured 150 us a step
    # at n = 357), so steps without a new landmark skip them.
    mean, cov = jax.lax.cond(
        jnp.any(placed), write, lambda mean, cov: (mean, cov), belief.mean, belief.cov
    )
    first_pose = jnp.broadcast_to(pose3[None, :], (m, 3))
    belief = belief._replace(
        mean=mean,
        cov=cov,
        active=belief.active.at[slot].set(True, mode="drop"),
        label=belief.label.at[slot].set(ids, mode="drop"),
        # slots are reused after a removal; uid names the landmark itself (counts.new is
        # incremented by the caller for exactly the placed returns)
        uid=belief.uid.at[slot].set(
            (belief.counts.new + jnp.cumsum(placed) - 1).astype(jnp.int32), mode="drop"
        ),
        first_seen_t=belief.first_seen_t.at[slot].set(belief.t, mode="drop"),
        first_seen_pose=belief.first_seen_pose.at[slot].set(first_pose, mode="drop"),
        obs_count=belief.obs_count.at[slot].set(1, mode="drop"),
        first_landmarks=belief.first_landmarks.at[slot].set(lm, mode="drop"),
    )
    return belief, jnp.where(placed, slot, -1), overflow, failed


def is_tentative(active, obs_count, window):
    """The landmarks still on trial: mapped, seen once so far, with the tentative window on
    (``window`` > 0 seconds). Works on arrays and on numpy values alike."""
    return active & (obs_count < 2) & (window > 0)


def remove_tentative(belief: Belief, window: Float[Array, ""]) -> tuple[Belief, Array]:
    """Drop landmarks seen once and not re-observed within ``window`` seconds (0: never).

    Removing a landmark marginalizes it out: its rows and columns are zeroed and its slot is
    free again. O(n^2) only in steps that remove something.
    """
    stale = is_tentative(belief.active, belief.obs_count, window) & (
        belief.t - belief.first_seen_t > window
    )

    def drop(b: Belief) -> Belief:
        keep = jnp.concatenate([jnp.ones(b.nav_dim, bool), jnp.repeat(~stale, 2)])
        return b._replace(
            mean=jnp.where(keep, b.mean, 0.0),
            cov=jnp.where(keep[:, None] & keep[None, :], b.cov, 0.0),
            active=b.active & ~stale,
            label=jnp.where(stale, -1, b.label),
            uid=jnp.where(stale, -1, b.uid),
            obs_count=jnp.where(stale, 0, b.obs_count),
        )

    belief = jax.lax.cond(jnp.any(stale), drop, lambda b: b, belief)
    return belief, jnp.sum(stale).astype(jnp.int32)


def _with(options: FilterOptions | None, **changes) -> FilterOptions:
    """``options`` (default ``FilterOptions()``) with the keyword settings that are given
    (not None) replaced: the old keyword arguments of :func:`run_filter` and :func:`step`."""
    if options is None:
        options = FilterOptions()
    if not isinstance(options, FilterOptions):
        raise TypeError(
            f"options must be a jaxslam.FilterOptions, got {type(options).__name__} "
            "(build it with FilterOptions(association=..., ...))"
        )
    changes = {k: v for k, v in changes.items() if v is not None}
    return options.replace(**changes) if changes else options


def step(
    params: FilterParams,
    belief: Belief,
    inputs: StepInputs,
    options: FilterOptions | None = None,
    *,
    association: str | None = None,
    jacobians: str | None = None,
    max_nodes: int | None = None,
    nav_gate_streak: int | None = None,
) -> tuple[Belief, StepOutputs]:
    """One grid step: predict, compass/DVL update, position fix, associate, joint sonar update,
    new landmarks.

    ``options`` (:class:`FilterOptions`; the keywords replace its fields) selects the
    association method, the ``jacobians``: ``"standard"`` (EKF, at the current estimate) or
    ``"fej"`` (first-estimates Jacobians, Huang, Mourikis and Roumeliotis 2008: the motion
    Jacobian's heading column from the predicted positions, see :func:`predict`; sonar
    Jacobians at the predicted pose and each landmark's initial estimate), ``max_nodes``, the
    JCBB hypotheses evaluated per step at most, and ``nav_gate_streak``, the consecutive
    nav-gate rejections of a sensor after which its readings are taken until one passes (see
    :class:`FilterParams`). Its loop settings are :func:`gated_step`'s.
    """
    options = _with(
        options,
        association=association,
        jacobians=jacobians,
        max_nodes=max_nodes,
        nav_gate_streak=nav_gate_streak,
    )
    belief, out, _ = _step(params, belief, inputs, options, None)
    return belief, out


def gated_step(
    params: FilterParams,
    detector: loop_closure.DetectorParams,
    carry: tuple[Belief, loop_closure.DetectorState],
    inputs: StepInputs,
    options: FilterOptions | None = None,
    *,
    association: str | None = None,
    anchor: str | None = None,
    jacobians: str | None = None,
    max_nodes: int | None = None,
    nav_gate_streak: int | None = None,
) -> tuple[tuple[Belief, loop_closure.DetectorState], StepOutputs]:
    """:func:`step` with the loop detector in ``gate`` mode: a return associated with a
    landmark first seen more than ``dt2`` ago is fused only at a detected loop and for ``dt3``
    seconds after it (the loop's re-observation phase); otherwise it is rejected. The
    detector's anchor is ``options.anchor``."""
    options = _with(
        options,
        association=association,
        anchor=anchor,
        jacobians=jacobians,
        max_nodes=max_nodes,
        nav_gate_streak=nav_gate_streak,
    )
    belief, state = carry
    belief, out, state = _step(params, belief, inputs, options, (detector, state))
    return (belief, state), out


def _step(params, belief, inputs, options: FilterOptions, loop):
    """One step (``loop``: ``(detector, state)`` of gate mode, or None); returns
    (belief, outputs, the detector state or None)."""
    _check_params(params)
    _check_type("belief", belief, Belief)
    _check_type("inputs", inputs, StepInputs)
    m = inputs.sonar.shape[0] if inputs.sonar.ndim == 2 else None
    if m == 0:  # no sonar slots: run with one empty slot, drop it from the outputs
        inputs = inputs._replace(
            sonar=jnp.zeros((1, 2), inputs.sonar.dtype),
            sonar_valid=jnp.zeros(1, bool),
            sonar_id=jnp.full(1, -1, jnp.int32),
        )
        belief, out, state = _step(params, belief, inputs, options, loop)
        return belief, _drop_sonar_slots(out), state
    noise = params.noise
    jacobians = options.jacobians
    model = options.model
    nd = _nav_dim(belief, model)
    belief = predict(noise, belief, inputs.control, inputs.dt, jacobians=jacobians, model=model)
    belief, nis_nav, dof_nav, ll_nav, per_sensor = update_nav(
        noise,
        belief,
        inputs.compass,
        inputs.compass_count,
        inputs.dvl,
        inputs.dvl_count,
        params.nav_gate_prob,
        options.nav_gate_streak,
        model,
    )
    belief, nis_fix, dof_fix, ll_fix = update_fix(
        belief, inputs.fix, inputs.fix_std, inputs.fix_count
    )
    detect_xy = belief.mean[0:2]
    z = inputs.sonar
    fej = (belief.prior_pose[0:3], belief.first_landmarks) if jacobians == "fej" else None
    dof = noise.sonar_dof if options.sonar_model == "student_t" else None
    gating = gate(
        belief.mean, belief.cov, belief.active, z, noise.r_range, noise.r_bearing, fej, dof
    )
    assoc = associate(
        options.association,
        gating,
        Returns(z, inputs.sonar_valid, inputs.sonar_id, options.exclusive_returns),
        belief.active,
        belief.label,
        params.gate_prob,
        params.new_landmark_prob,
        joint=JointModel(belief.cov, noise.r_range, noise.r_bearing),
        max_nodes=options.max_nodes,
    )
    loop_detected = jnp.zeros((), bool)
    if loop is not None:
        assoc, loop_detected, loop = _loop_gate(belief, assoc, detect_xy, loop, options.anchor)
    fuse = assoc.kind == Assoc.FUSED
    belief, nis_sonar, dof_sonar, ll_sonar = update_sonar(
        noise, belief, gating, assoc.slot, fuse, z, options.sonar_model, options.sonar_iterations
    )
    # A skipped (failed) joint update fused nothing: its returns count as rejected.
    failed = fuse & (dof_sonar == 0)
    fuse = fuse & ~failed
    assoc = assoc._replace(kind=jnp.where(failed, Assoc.REJECTED, assoc.kind).astype(jnp.int32))
    belief = belief._replace(obs_count=belief.obs_count.at[assoc.slot].add(fuse, mode="drop"))
    new = assoc.kind == Assoc.NEW
    z_safe = jnp.where(new[:, None], z, 1.0)  # keep NaNs of skipped returns out of the math
    belief, new_slot, overflow, init_failed = add_landmarks(
        noise, belief, z_safe, new, inputs.sonar_id
    )
    kind = jnp.where(overflow, Assoc.MAP_FULL, assoc.kind)
    kind = jnp.where(init_failed, Assoc.REJECTED, kind).astype(jnp.int32)
    any_init_failed = jnp.any(init_failed)
    slot = jnp.where(fuse, assoc.slot, new_slot)
    belief, n_removed = remove_tentative(belief, params.tentative_window)

    c = belief.counts

    def n_kind(k):
        return jnp.sum(kind == k).astype(jnp.int32)

    n_overflow = n_kind(Assoc.MAP_FULL)
    counts = c._replace(
        fused=c.fused + n_kind(Assoc.FUSED),
        new=c.new + n_kind(Assoc.NEW),
        rejected=c.rejected + n_kind(Assoc.REJECTED),
        invalid=c.invalid + n_kind(Assoc.INVALID),
        landmark_overflow=c.landmark_overflow + n_overflow,
        return_overflow=c.return_overflow + inputs.sonar_overflow.astype(jnp.int32),
        failed_updates=c.failed_updates + any_init_failed.astype(jnp.int32),
        removed=c.removed + n_removed,
        search_truncated=c.search_truncated + assoc.truncated.astype(jnp.int32),
    )
    status = (
        belief.status
        | jnp.where(n_overflow > 0, RESULTS.LANDMARK_OVERFLOW, 0)
        | jnp.where(inputs.sonar_overflow > 0, RESULTS.RETURN_OVERFLOW, 0)
        | jnp.where(any_init_failed, RESULTS.UPDATE_FAILED, 0)
        | jnp.where(_params_invalid(params), RESULTS.INVALID_PARAMS, 0)
    ).astype(jnp.int32)
    belief = belief._replace(counts=counts, status=status)
    out = StepOutputs(
        t=belief.t,
        pose=belief.mean[:5],
        pose_cov=belief.cov[:5, :5],
        assoc_slot=slot.astype(jnp.int32),
        assoc_uid=jnp.where(slot >= 0, belief.uid[jnp.maximum(slot, 0)], -1).astype(jnp.int32),
        assoc_kind=kind,
        assoc_nodes=assoc.nodes,
        assoc_first_t=belief.first_seen_t[jnp.maximum(slot, 0)],
        assoc_first_xy=belief.first_seen_pose[jnp.maximum(slot, 0), 0:2],
        detect_xy=detect_xy,
        loop_detected=loop_detected,
        nis_nav=nis_nav,
        dof_nav=dof_nav,
        nis_sonar=nis_sonar,
        dof_sonar=dof_sonar,
        nis_compass=per_sensor[0],
        nis_dvl=per_sensor[1],
        dof_compass=per_sensor[2],
        dof_dvl=per_sensor[3],
        nis_fix=nis_fix,
        dof_fix=dof_fix,
        bias=belief.mean[5:nd],
        bias_cov=belief.cov[5:nd, 5:nd],
        pose_bias_cov=belief.cov[:5, 5:nd],
        loglik=ll_nav + ll_fix + ll_sonar,
        n_landmarks=jnp.sum(belief.active).astype(jnp.int32),
        status=belief.status,
    )
    return belief, out, None if loop is None else loop[1]


def _loop_gate(belief: Belief, assoc, detect_xy, loop, anchor):
    """Detect on this step's provisional associations, then drop the fusion of old landmarks
    unless a loop is detected now or was within the last ``dt3`` seconds."""
    detector, state = loop
    slot = jnp.maximum(assoc.slot, 0)
    inputs = loop_closure.DetectorInputs(
        t=belief.t,
        xy=detect_xy,
        kind=assoc.kind,
        slot=assoc.slot,
        first_t=belief.first_seen_t[slot],
        first_xy=belief.first_seen_pose[slot, 0:2],
    )
    state, det = loop_closure.detector_step(detector, state, inputs, anchor=anchor)
    in_loop = det.detected | (belief.t - state.last_loop_t < detector.dt3)
    old = (assoc.kind == Assoc.FUSED) & (belief.t - belief.first_seen_t[slot] > detector.dt2)
    kind = jnp.where(old & ~in_loop, Assoc.REJECTED, assoc.kind).astype(jnp.int32)
    assoc = assoc._replace(kind=kind, slot=jnp.where(old & ~in_loop, -1, assoc.slot))
    return assoc, det.detected, (detector, state)


# ---------------------------------------------------------------------------------------------
# Entry checks: types, shapes and ranges at trace time, with messages naming the argument


_NOISE_SHAPES = {
    "q_xy": (2,),
    "q_phi": (),
    "q_v": (2,),
    "r_range": (),
    "r_bearing": (),
    "r_heading": (),
    "r_vel": (2,),
    **{name: () for name in NoiseParams._fields[7:]},  # the bias states' (scalars)
}
# Probabilities of FilterParams: (name, whether 1 is allowed)
_PROBABILITIES = (("gate_prob", False), ("new_landmark_prob", False), ("nav_gate_prob", True))
# Kinds of the pytree fields: "f" floating (the belief's dtype), "i" int32, "b" bool
_INPUT_KINDS = {
    "dt": "f",
    "control": "f",
    "compass": "f",
    "compass_count": "i",
    "dvl": "f",
    "dvl_count": "i",
    "sonar": "f",
    "sonar_valid": "b",
    "sonar_id": "i",
    "sonar_overflow": "i",
    "fix": "f",
    "fix_std": "f",
    "fix_count": "i",
}
_BELIEF_KINDS = {
    "mean": "f",
    "cov": "f",
    "active": "b",
    "label": "i",
    "uid": "i",
    "first_seen_t": "f",
    "first_seen_pose": "f",
    "obs_count": "i",
    "t": "f",
    "status": "i",
    "counts": "i",
    "nav_streak": "i",
    "prior_pose": "f",
    "first_landmarks": "f",
}


def _check_type(name, value, cls):
    if not isinstance(value, cls):
        raise TypeError(
            f"{name} must be a jaxslam.{cls.__name__}, got {type(value).__name__} "
            f"(build it with {cls.__name__}(...) or the jaxslam functions that return one)"
        )


def _concrete(x):
    """``x`` as a numpy array, or None when it is traced (inside jit, vmap, grad)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _check_params(params) -> None:
    """Types and shapes of ``params``; the gate probabilities' ranges when they are concrete
    (traced ones out of range set :attr:`RESULTS.INVALID_PARAMS` in the run instead)."""
    _check_type("params", params, FilterParams)
    _check_type("params.noise", params.noise, NoiseParams)
    expect = {f"noise.{k}": v for k, v in _NOISE_SHAPES.items()}
    expect.update(gate_prob=(), new_landmark_prob=(), tentative_window=(), nav_gate_prob=())
    for name, shape in expect.items():
        value = params.noise if name.startswith("noise.") else params
        value = getattr(value, name.removeprefix("noise."))
        got = jnp.shape(value)
        if got != shape:
            hint = (
                " (a batch of parameters? map over it with jax.vmap)"
                if len(got) > len(shape)
                else ""
            )
            raise ValueError(f"params.{name} has shape {got}, expected {shape}{hint}")
        dtype = jnp.result_type(value)
        if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)):
            raise TypeError(f"params.{name} must be a real number, got dtype {dtype}")
    for name, one_ok in _PROBABILITIES:
        value = _concrete(getattr(params, name))
        if value is None:
            continue
        if not (0 < value < 1 or (one_ok and value == 1)):
            interval = "(0, 1] (1: off)" if one_ok else "(0, 1)"
            raise ValueError(
                f"params.{name} must lie in {interval}, got {value} (as {value.dtype})"
            )


def _params_invalid(params) -> Array:
    """True when a gate probability lies outside its range (traced check, for the status)."""
    bad = jnp.zeros((), bool)
    for name, one_ok in _PROBABILITIES:
        p = jnp.asarray(getattr(params, name))
        bad = bad | ~((p > 0) & ((p <= 1) if one_ok else (p < 1)))
    return bad


def _drop_sonar_slots(out: StepOutputs) -> StepOutputs:
    """The outputs of a run padded to one sonar slot, with that slot removed (M = 0)."""
    return out._replace(
        **{
            k: getattr(out, k)[..., :0] if k != "assoc_first_xy" else out.assoc_first_xy[..., :0, :]
            for k in ("assoc_slot", "assoc_uid", "assoc_kind", "assoc_first_t", "assoc_first_xy")
        }
    )


def _check_shapes(belief: Belief, inputs: StepInputs, model: NavModel = PAPER_MODEL) -> None:
    mean_shape = jnp.shape(belief.mean)
    if len(mean_shape) != 1:
        raise ValueError(
            f"belief0.mean has shape {mean_shape}, expected (n,): run_filter takes one belief; "
            "for a batch of beliefs (and inputs) use jax.vmap(run_filter, ...)"
        )
    n_max = jnp.shape(belief.active)[-1] if jnp.ndim(belief.active) else -1
    if n_max < 1:
        raise ValueError(
            f"belief0 has {max(n_max, 0)} landmark slots (active {jnp.shape(belief.active)}); "
            "init_belief(..., n_max) needs n_max >= 1"
        )
    n = model.nav_dim + 2 * n_max
    if mean_shape[0] != n and mean_shape[0] - 2 * n_max >= models.POSE_DIM:
        raise ValueError(
            f"belief0 has a navigation block of {mean_shape[0] - 2 * n_max} entries but "
            f"options.model {model.biases or '(no bias states)'} has {model.nav_dim}: build "
            "it with init_belief(..., model=options.model)"
        )
    expect_belief = {
        "mean": (n,),
        "cov": (n, n),
        "active": (n_max,),
        "label": (n_max,),
        "uid": (n_max,),
        "first_seen_t": (n_max,),
        "first_seen_pose": (n_max, 3),
        "obs_count": (n_max,),
        "t": (),
        "status": (),
        "nav_streak": (2,),
        "prior_pose": (models.POSE_DIM,),
        "first_landmarks": (n_max, 2),
    }
    expect_belief.update({f"counts.{k}": () for k in Counters._fields})
    for name, shape in expect_belief.items():
        value = belief.counts if name.startswith("counts.") else belief
        got = jnp.shape(getattr(value, name.removeprefix("counts.")))
        if got != shape:
            raise ValueError(
                f"belief0.{name} has shape {got}, expected {shape} (n_max={n_max}; "
                "build beliefs with init_belief)"
            )
    t = jnp.shape(inputs.dt)
    if len(t) != 1:
        what = (
            "a single step (use jaxslam.step, or add a time axis)"
            if len(t) == 0
            else "a batch of missions? use jax.vmap(run_filter, ...)"
        )
        raise ValueError(f"inputs need one leading time axis; inputs.dt has shape {t} ({what})")
    sonar = jnp.shape(inputs.sonar)
    m = sonar[1:2] if len(sonar) == 3 else (jnp.shape(inputs.sonar_valid)[1:2] or (0,))
    expect = {
        "control": t + (3,),
        "compass": t,
        "compass_count": t,
        "dvl": t + (2,),
        "dvl_count": t,
        "sonar": t + m + (2,),
        "sonar_valid": t + m,
        "sonar_id": t + m,
        "sonar_overflow": t,
        "fix": t + (2,),
        "fix_std": t,
        "fix_count": t,
    }
    for name, shape in expect.items():
        got = jnp.shape(getattr(inputs, name))
        if got != shape:
            raise ValueError(f"inputs.{name} has shape {got}, expected {shape} (T={t[0]})")


# ---------------------------------------------------------------------------------------------
# The scan driver and its observe hooks


@dataclasses.dataclass(frozen=True)
class Observe:
    """What the scan keeps of each step: a frozen (hashable) hook, a static argument of the
    driver. ``init(belief0)`` gives the accumulator carried through the scan (None: none);
    ``hook(acc, prior, inputs, belief, out, extra)`` sees the belief before (``prior``) and
    after (``belief``) a step, the step's :class:`StepInputs` and :class:`StepOutputs` and its
    slice of the ``extra`` per-step data, and returns ``(acc, y)``; the ``y`` are stacked over
    the steps and ``finish(acc, ys)`` is what :func:`run_filter` returns beside the final
    belief. Subclass it (a frozen dataclass whose fields are static settings) for other
    reductions; a padding step of a checkpointed run leaves ``acc`` unchanged."""

    def init(self, belief0: Belief) -> Any:
        """The accumulator before the first step."""
        return None

    def hook(self, acc, prior: Belief, inputs, belief: Belief, out: StepOutputs, extra):
        """One step: the new accumulator and what to keep of this step."""
        raise NotImplementedError

    def finish(self, acc, ys):
        """What the run returns beside the final belief."""
        return ys


@dataclasses.dataclass(frozen=True)
class KeepOutputs(Observe):
    """The default: every step's :class:`StepOutputs`."""

    def hook(self, acc, prior, inputs, belief, out, extra):
        """Keep every step's outputs."""
        return acc, out


@dataclasses.dataclass(frozen=True)
class KeepLoglik(Observe):
    """Each step's innovation log-likelihood only (``(T,)``; what a noise fit differentiates)."""

    def hook(self, acc, prior, inputs, belief, out, extra):
        """Keep each step's innovation log-likelihood."""
        return acc, out.loglik


OUTPUTS = KeepOutputs()
LOGLIK = KeepLoglik()


def _scan(body, carry, xs, segment: int):
    """``lax.scan(body, carry, xs)``; with ``segment`` > 0 a scan of ``jax.checkpoint``
    segments of that many steps, each the plain scan (the time axis zero-padded to whole
    segments, the padding's ``y`` dropped): reverse mode then stores the carry at the segment
    boundaries only and recomputes one segment at a time."""
    if not segment:
        return jax.lax.scan(body, carry, xs)
    steps = jax.tree.leaves(xs)[0].shape[0]
    pad = (-steps) % segment
    valid = jnp.ones(steps, bool)  # padded with False

    def padded(a):
        a = jnp.concatenate([a, jnp.zeros((pad, *a.shape[1:]), a.dtype)])
        return a.reshape(a.shape[0] // segment, segment, *a.shape[1:])

    def masked(c, x):  # a padding step must leave the accumulator (carry[-1]) unchanged
        new, y = body(c, x[0])
        acc = jax.tree.map(lambda n, o: jnp.where(x[1], n, o), new[-1], c[-1])
        return (*new[:-1], acc), y

    inner = masked if pad else (lambda c, x: body(c, x[0]))
    segments = jax.checkpoint(lambda c, x: _scan(inner, c, x, 0))
    carry, ys = _scan(segments, carry, jax.tree.map(padded, (xs, valid)), 0)
    # (not reshape(-1, ...): an output of size 0, such as bias with no bias states, is legal)
    return carry, jax.tree.map(
        lambda a: a.reshape(a.shape[0] * a.shape[1], *a.shape[2:])[:steps], ys
    )


def _drive(params, belief0, inputs, detector, extra, options: FilterOptions, observe: Observe):
    """The one scan over filter steps, for every front end: :func:`step` (or
    :func:`gated_step` with ``options.loop_gate``) over the time axis of ``inputs``, the
    ``detector`` beside the filter in monitor mode when it is given without ``loop_gate``
    (its detections in ``out.loop_detected``, as :func:`jaxslam.loop_closure.detect` would
    find afterwards), ``observe`` choosing what is kept, in checkpointed segments of
    ``options.checkpoint`` steps if asked. Returns (final belief, ``observe.finish(...)``)."""
    state0 = None
    if detector is not None:
        buffer = options.buffer if options.anchor == "nearest" else 0
        state0 = loop_closure.init_detector(belief0.n_max, buffer, belief0.mean.dtype)
    acc0 = observe.init(belief0)

    def body(carry, xs):
        prior, state, acc = carry
        inp, ext = xs
        if options.loop_gate:
            (belief, state), out = gated_step(params, detector, (prior, state), inp, options)
        else:
            belief, out = step(params, prior, inp, options)
            if state is not None:
                detector_in = loop_closure.inputs_from_outputs(out)
                state, det = loop_closure.detector_step(
                    detector, state, detector_in, anchor=options.anchor
                )
                out = out._replace(loop_detected=det.detected)
        acc, y = observe.hook(acc, prior, inp, belief, out, ext)
        return (belief, state, acc), y

    (final, _, acc), ys = _scan(body, (belief0, state0, acc0), (inputs, extra), options.checkpoint)
    return final, observe.finish(acc, ys)


_drive_jit = jax.jit(_drive, static_argnames=("options", "observe"))


def _cast(x, kind, dtype, name):
    x = jnp.asarray(x)
    if not (
        jnp.issubdtype(x.dtype, jnp.floating)
        or jnp.issubdtype(x.dtype, jnp.integer)
        or jnp.issubdtype(x.dtype, jnp.bool_)
    ):
        raise TypeError(f"{name} must be real numbers, got dtype {x.dtype}")
    return x.astype({"f": dtype, "i": jnp.int32, "b": jnp.bool_}[kind])


def _cast_fields(tree, kinds, dtype, name):
    return type(tree)(
        **{
            k: jax.tree.map(
                lambda x, k=k: _cast(x, kinds[k], dtype, f"{name}.{k}"), getattr(tree, k)
            )
            for k in tree._fields
        }
    )


def _as_dtype(tree, dtype, name="params"):
    """Every leaf (Python scalars, ints, float32 or float64 arrays) as ``dtype``: one compile
    per dtype, whatever mix the caller passes; the parameters stay a pytree of floats."""
    return jax.tree.map(lambda x: _cast(x, "f", dtype, name), tree)


# The FilterOptions fields that run_filter also takes as keywords (``loop_gate`` may be the
# detector's thresholds, which then switch the gate on).
RUN_FILTER_OVERRIDES = (
    "association",
    "jacobians",
    "anchor",
    "buffer",
    "max_nodes",
    "nav_gate_streak",
    "loop_gate",
)


def run_filter(
    params: FilterParams,
    belief0: Belief,
    inputs: StepInputs,
    options: FilterOptions | None = None,
    *,
    detector: loop_closure.DetectorParams | None = None,
    observe: Observe = OUTPUTS,
    extra=None,
    checkpoint: int | None = None,
    throw: bool = False,
    **overrides,
) -> tuple[Belief, Any]:
    """Run the EKF-SLAM over a whole mission: ``lax.scan(partial(step, params), belief0, inputs)``.

    ``inputs`` carries a leading time axis. Returns the final belief and per-step outputs.
    Errors inside the run are reported in ``belief.status`` (:class:`RESULTS`); with
    ``throw=True`` a non-zero status raises :class:`FilterError` naming the status bits (or,
    when ``run_filter`` is itself traced, an equinox runtime error listing them). The belief
    picks the dtype: floating parameters, inputs and belief leaves are cast to the dtype of
    ``belief0.mean`` (JAX's default float if that is not floating), counts to int32 and masks to
    bool, so the caller picks float32 or float64 through ``init_belief``. Types, shapes and
    the gate probabilities are checked at trace time (TypeError / ValueError naming the
    argument). Compiled once per shape, dtype and ``options``; jit, vmap and grad (with
    respect to ``params``, a pytree of floats) compose with it.

    ``options`` (:class:`FilterOptions`, the compiled program's single static argument) holds
    the association method, the ``jacobians`` (``"fej"``: the first-estimates EKF),
    ``max_nodes``, ``nav_gate_streak`` (see :func:`step`), the loop gate with its ``anchor``
    and ``buffer`` and the ``checkpoint`` segment length; ``overrides``, keywords of the same
    names (:data:`RUN_FILTER_OVERRIDES`), replace its fields (the older way to pass them).
    ``options.loop_gate`` switches on the detector's ``gate`` mode (see :func:`gated_step`)
    with the traced thresholds ``detector`` (default
    :func:`jaxslam.loop_closure.default_detector`); ``loop_gate=thresholds`` sets both.
    Without the gate the filter fuses every association and a ``detector`` given runs beside
    it on each step's outputs (monitor mode; its flags in ``out.loop_detected``).
    ``observe`` (an :class:`Observe`) chooses what is kept per step (default every
    :class:`StepOutputs`), with ``extra``, per-step data of the same leading length handed
    to it.
    """
    refuse_unknown_keywords("run_filter", overrides, RUN_FILTER_OVERRIDES)
    if isinstance(overrides.get("loop_gate"), loop_closure.DetectorParams):
        detector, overrides["loop_gate"] = overrides["loop_gate"], True
    options = _with(options, **overrides, checkpoint=checkpoint)
    if not isinstance(observe, Observe):
        raise TypeError(f"observe must be a jaxslam.ekf.Observe, got {type(observe).__name__}")
    _check_type("params", params, FilterParams)
    _check_type("belief0", belief0, Belief)
    _check_type("belief0.counts", belief0.counts, Counters)
    _check_type("inputs", inputs, StepInputs)
    dtype = jnp.asarray(belief0.mean).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = _default_float()
    belief0 = _cast_fields(belief0, _BELIEF_KINDS, dtype, "belief0")
    inputs = _cast_fields(inputs, _INPUT_KINDS, dtype, "inputs")
    params = _as_dtype(params, dtype)
    _check_shapes(belief0, inputs, options.model)
    _check_params(params)
    if options.loop_gate and detector is None:
        detector = loop_closure.default_detector(dtype)
    if detector is not None:
        detector = loop_closure.cast_params(detector, dtype)
    final, out = _drive_jit(params, belief0, inputs, detector, extra, options, observe)
    if throw:
        status = _concrete(final.status)
        if status is None:  # run_filter is itself traced: a runtime check
            message = (
                "jaxslam: filter status is not SUCCESSFUL (bits: "
                + "; ".join(f"{b.name}={int(b)}: {m}" for b, m in RESULT_MEANINGS.items())
                + ")"
            )
            final = eqx.error_if(final, final.status != 0, message)
        elif int(status) != 0:
            raise FilterError(
                f"jaxslam: filter status is not SUCCESSFUL: status {int(status)} = "
                f"{RESULTS.describe(status)}"
            )
    return final, out


def no_sonar(inputs: StepInputs, keep_slots: bool = True) -> StepInputs:
    """The same inputs with every sonar return removed: the filter then dead-reckons.

    ``keep_slots=False`` also drops the (empty) sonar slots: the same track from a smaller
    program that compiles faster and that inputs with any number of slots share (the
    outputs' per-return fields then have no columns). Works with any leading axes."""
    if keep_slots:
        return inputs._replace(sonar_valid=jnp.zeros_like(inputs.sonar_valid))
    return inputs._replace(
        sonar=jnp.asarray(inputs.sonar)[..., :0, :],
        sonar_valid=jnp.asarray(inputs.sonar_valid)[..., :0],
        sonar_id=jnp.asarray(inputs.sonar_id)[..., :0],
    )
