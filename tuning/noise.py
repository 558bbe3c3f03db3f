"""Noise models fitted to mission logs by maximum likelihood.

The negative log-likelihood of the innovations (prediction-error decomposition, summed over
the compass/DVL and sonar updates of every step of every log) is minimised over the log of
seven standard deviations with optimistix's BFGS, in coordinates whitened by a
forward-difference Hessian at the start (:func:`whitening`: the search starts with the
curvature instead of learning it over dozens of steps, each a gradient through the whole
filter); each later round starts with the curvature the one before learnt
(:func:`rewhitening`). Associations are held fixed while fitting:
a first pass with the configured method (e.g. ICNN) labels each sonar return with its
landmark, the fit runs with those labels (``known`` association), then the logs are
re-associated with the fitted noise and the fit repeated until the labels stop changing (the
rounds before that stop at :data:`COARSE_TOL` standard errors, the last at ``tol``).

The gradient is reverse mode through a scan of checkpointed segments (``jax.checkpoint``
over :data:`CHUNK` filter steps): a few filter passes per gradient whatever the number of
parameters, with memory of the segment boundaries plus one segment, where plain reverse mode
would store the covariance of every step (measured 3x faster than forward mode with seven
tangents, the same gradient to 15 digits). Standard errors come from the Hessian of the negative
log-likelihood in the log parameters (forward differences of the exact gradient at the
estimate; delta method for the standard deviations). A parameter
no reading depends on (the sonar noise of a navigation-only log, or the position random walk
without sonar) has an exactly zero gradient: it is held at its starting value and reported as
not identifiable. No standard deviation is fitted below 1/``FLOOR_RATIO`` of its start: one
the likelihood drives there (a reading smoother than white noise, such as an AHRS heading that
is already a filter output) is reported ``at_floor``, without a standard error.

Where the config's ``model`` enables bias states, their random-walk densities and initial
standard deviations (:data:`BIAS_PARAMETERS`) are fitted too, in log scale with the same
optimiser, after the seven of :data:`NAMES` (:func:`names_for`); with no bias state the fit is
the seven-parameter one, unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxslam import capacity, grid, runner
from jaxslam.config import MAX_SONAR_DOF, MIN_SONAR_DOF, Config
from jaxslam.contracts import Assoc
from jaxslam.ekf import LOGLIK, FilterOptions, NoiseParams, StepInputs, init_belief, run_filter
from jaxslam.logs import MissionLog
from jaxslam.pipeline import initial_state
from jaxslam.stats import chi2_interval

# fitted quantity -> (NoiseParams field, unit); vector fields share one value (isotropic)
PARAMETERS = {
    "position_process_std": ("q_xy", "m/sqrt(s)"),
    "heading_process_std": ("q_phi", "rad/sqrt(s)"),
    "velocity_process_std": ("q_v", "m/s/sqrt(s)"),
    "range_std": ("r_range", "m"),
    "bearing_std": ("r_bearing", "rad"),
    "compass_std": ("r_heading", "rad"),
    "dvl_std": ("r_vel", "m/s"),
}
NAMES = tuple(PARAMETERS)
# the bias states' noise: fitted quantity -> (NoiseParams field, unit, the model's state); a
# parameter is fitted only where the config's model enables its state (the misalignment is a
# constant: its initial standard deviation only)
BIAS_PARAMETERS = {
    "gyro_bias_walk": ("gyro_bias_walk", "rad/s/sqrt(s)", "gyro_bias"),
    "gyro_bias_std": ("gyro_bias_std", "rad/s", "gyro_bias"),
    "compass_bias_walk": ("compass_bias_walk", "rad/sqrt(s)", "compass_bias"),
    "compass_bias_std": ("compass_bias_std", "rad", "compass_bias"),
    "dvl_scale_walk": ("dvl_scale_walk", "1/sqrt(s)", "dvl_scale"),
    "dvl_scale_std": ("dvl_scale_std", "1", "dvl_scale"),
    "dvl_misalignment_std": ("dvl_misalignment_std", "rad", "dvl_misalignment"),
}
# With the Student-t sonar model (noise.sonar_model): its degrees of freedom, in log scale too
# (range_std and bearing_std are then the t's scale); kept within the config's range.
SONAR_PARAMETERS = {"sonar_dof": ("sonar_dof", "1")}
# The heading noise from turns (noise.heading_turn_std): fitted where the config switches it
# on (a start above 0; log scale).
MOTION_PARAMETERS = {"heading_turn_std": ("heading_turn_std", "rad/sqrt(rad)")}
UNITS = {
    **{n: u for n, (_, u) in MOTION_PARAMETERS.items()},
    **{n: u for n, (_, u) in PARAMETERS.items()},
    **{n: u for n, (_, u) in SONAR_PARAMETERS.items()},
    **{n: u for n, (_, u, _) in BIAS_PARAMETERS.items()},
}
FLOOR_RATIO = 1e3  # no standard deviation is fitted below its start value / FLOOR_RATIO
_LOG_DOF = (math.log(MIN_SONAR_DOF), math.log(MAX_SONAR_DOF))  # the fitted dof's range


def names_for(model, sonar_model: str = "gaussian", turn: bool = False) -> tuple[str, ...]:
    """The fitted parameters under ``model`` (a :class:`jaxslam.NavModel`, or None): the seven
    of :data:`NAMES`, then with ``turn`` the heading noise from turns
    (:data:`MOTION_PARAMETERS`), then the noise of each enabled bias state
    (:data:`BIAS_PARAMETERS`), then with ``sonar_model`` ``"student_t"`` the t's degrees of
    freedom (:data:`SONAR_PARAMETERS`)."""
    extra = tuple(n for n, (_, _, state) in BIAS_PARAMETERS.items() if getattr(model, state, False))
    sonar = tuple(SONAR_PARAMETERS) if sonar_model == "student_t" else ()
    motion = tuple(MOTION_PARAMETERS) if turn else ()
    return NAMES + motion + extra + sonar


def fitted_names(options, size: int) -> tuple[str, ...]:
    """The names of a fit's ``size`` log standard deviations under ``options`` (a
    :class:`jaxslam.contracts.FilterOptions`): :func:`names_for` its model and sonar model,
    with the heading noise from turns where ``size`` has room for it."""
    names = names_for(options.model, options.sonar_model)
    return names if size == len(names) else names_for(options.model, options.sonar_model, True)


def _field(name: str) -> str:
    for table in (PARAMETERS, MOTION_PARAMETERS, BIAS_PARAMETERS, SONAR_PARAMETERS):
        if name in table:
            return table[name][0]
    raise KeyError(name)


def noise_of(theta: jnp.ndarray, template: NoiseParams, names=NAMES) -> NoiseParams:
    """NoiseParams from log standard deviations in the order of ``names`` (default
    :data:`NAMES`; the fields not fitted are the template's)."""
    sig = jnp.exp(theta)
    fields = {}
    for i, name in enumerate(names):
        field = _field(name)
        shape = jnp.shape(getattr(template, field))
        fields[field] = jnp.broadcast_to(sig[i], shape).astype(theta.dtype)
    return template._replace(**fields)


def theta_of(noise: NoiseParams, names=NAMES) -> np.ndarray:
    """Log standard deviations (vector fields: the geometric mean of their components); a
    noise of exactly 0 is -inf (:func:`fit_noise` holds it at 0)."""
    with np.errstate(divide="ignore"):
        values = [np.mean(np.log(np.asarray(getattr(noise, _field(n)), float))) for n in names]
    return np.array(values)


class Prepared(NamedTuple):
    """Logs gridded and padded to one batch, with their initial states."""

    inputs: StepInputs  # (L, T, ...) gridded and padded logs
    pose0: np.ndarray  # (L, 5)
    std0: np.ndarray  # (L, 5)
    steps: list[int]


def prepare(logs: list[MissionLog], cfg: Config) -> Prepared:
    """Grid every log on its own IMU period and pad them to one shape."""
    f = cfg.filter
    gridded = [grid.grid_log(log, dt=f.dt, m_max=f.m_max) for log in logs]
    steps = [inp.dt.shape[0] for inp, _ in gridded]
    m = max(inp.sonar_valid.shape[1] for inp, _ in gridded)
    padded = [grid.pad_inputs(inp, max(steps), m) for inp, _ in gridded]
    inputs = jax.tree.map(lambda *a: np.stack(a), *padded)
    states = [initial_state(log, cfg) for log in logs]
    return Prepared(
        inputs, np.stack([s[0] for s in states]), np.stack([s[1] for s in states]), steps
    )


def _dtype(cfg: Config):
    return cfg.dtype


# The filter of the fit: known association (the labels held fixed); fit_noise takes the
# other settings (Jacobians) from the config, see known_options
KNOWN = FilterOptions(association="known")


def known_options(cfg: Config) -> FilterOptions:
    """The config's filter options with known association: the filter whose likelihood the fit
    maximizes (:func:`associate` labels the returns with the config's own method)."""
    return cfg.options(association="known")


def _filter_logs(params, inputs, pose0, std0, n_max, options: FilterOptions):
    """Per-step outputs of every log (leading log axis), each from its own initial state: the
    batch filtered in segments with its capacity following the maps, ``n_max`` the ceiling
    (:func:`jaxslam.runner.run_segments`; the same outputs as at full capacity)."""

    def one(p0, s0):
        return init_belief(p0, s0, n_max, dtype=p0.dtype, model=options.model, noise=params.noise)

    b0 = jax.vmap(one)(pose0, std0)
    segment = runner.segment_length(inputs.dt.shape[1])
    return runner.run_segments(params, b0, inputs, options, "vmap", segment)[1]


def _associate_pass(params, inputs, pose0, std0, options, n_max):
    out = _filter_logs(params, inputs, pose0, std0, n_max, options)
    return out.assoc_kind, out.assoc_uid


def associate(prep: Prepared, cfg: Config, noise: NoiseParams) -> np.ndarray:
    """Landmark label of every sonar return (L, T, M) under ``noise``; -1: not used.

    A landmark seen only once carries no information about the noise and is dropped too."""
    dtype = _dtype(cfg)
    params = cfg.filter_params(dtype)._replace(noise=noise)
    kind, uid = _associate_pass(
        params,
        prep.inputs,
        jnp.asarray(prep.pose0, dtype),
        jnp.asarray(prep.std0, dtype),
        cfg.options(),
        cfg.filter.n_max,
    )
    return labels_from(np.asarray(kind), np.asarray(uid))


def labels_from(kind: np.ndarray, uid: np.ndarray) -> np.ndarray:
    """Landmark label of every sonar return (L, T, M) of a pass's association codes and
    landmark numbers (``StepOutputs.assoc_kind``, ``assoc_uid``): the landmark a return was
    fused with or started, -1 for the others and for landmarks seen only once (they carry no
    information about the noise, nor a loop)."""
    labels = np.where((kind == Assoc.FUSED) | (kind == Assoc.NEW), uid, -1)
    for i in range(labels.shape[0]):  # per log
        ids, counts = np.unique(labels[i][labels[i] >= 0], return_counts=True)
        once = ids[counts < 2]
        labels[i][np.isin(labels[i], once)] = -1
    return labels


def canonical(labels: np.ndarray) -> np.ndarray:
    """Labels renumbered by first appearance per log (equal partitions compare equal)."""
    out = np.full_like(labels, -1)
    for i in range(labels.shape[0]):
        flat = labels[i].reshape(-1)
        _, first = np.unique(flat[flat >= 0], return_index=True)
        order = np.unique(flat[flat >= 0])[np.argsort(first)]
        lut = {int(v): k for k, v in enumerate(order)}
        out[i].reshape(-1)[:] = [lut.get(int(v), -1) for v in flat]
    return out


def labelled_slots(labels: np.ndarray) -> int:
    """Landmark slots the known-association passes need: one per label (canonical labels are
    0..L-1), rounded up to a multiple of 8 so that a few changed labels do not recompile. Far
    fewer than the configured capacity, which must also hold tentative and clutter landmarks:
    the cost of a step is quadratic in it (results do not depend on unused slots)."""
    top = int(labels.max()) + 1 if labels.size else 0
    return max(8, -(-top // 8) * 8)


def slot_plan(
    labels: np.ndarray, first_rung: int | None = None, block: int | None = None
) -> tuple[tuple[int, int], ...]:
    """The landmark capacity of the known-association passes along the time axis: pieces
    ``(stop, slots)``, each running from the stop of the one before, at the smallest rung of
    :func:`jaxslam.capacity.ladder` (up to :func:`labelled_slots`; ``first_rung``: its
    smallest) that holds every label seen by the end of the piece, in any log (canonical
    labels: the slots in use at a step are one more than the highest label seen so far).
    A piece ends at a multiple of ``block`` steps (default 8 :data:`CHUNK`) at or before the
    first step that needs the next rung, so that a few changed labels rarely change the plan
    (a new plan compiles the gradient again). The cost of a step is quadratic in its slots: a
    map that grows along the mission pays for what it has, not for what it will have."""
    block = block or 8 * CHUNK
    steps = labels.shape[1]
    top = labelled_slots(labels)
    if labels.size:  # the highest label seen by each step, in any log, plus one
        used = np.maximum.accumulate(labels.reshape(labels.shape[0], steps, -1).max(axis=(0, 2)))
        used = used + 1
    else:
        used = np.zeros(steps, int)
    plan, start = [], 0
    for slots in capacity.ladder(top, first_rung):
        over = np.flatnonzero(used > slots)
        stop = steps if over.size == 0 else int(over[0]) // block * block
        if stop > start:
            plan.append((stop, int(slots)))
            start = stop
        if start >= steps:
            break
    return tuple(plan) or ((steps, top),)


def labelled_inputs(prep: Prepared, labels: np.ndarray) -> StepInputs:
    """The inputs with each return's landmark label as its identity (-1: left out)."""
    valid = np.asarray(prep.inputs.sonar_valid) & (labels >= 0)
    return prep.inputs._replace(sonar_valid=valid, sonar_id=np.where(valid, labels, -1))


# Steps per checkpointed segment of the reverse-mode gradient: the backward pass keeps the
# belief at every segment boundary and recomputes one segment at a time, so memory grows with
# T / CHUNK + CHUNK beliefs instead of T.
CHUNK = 64

# The tolerance (standard errors) of the association rounds before the labels settle; the
# round after they do refits them to fit_noise's ``tol``.
COARSE_TOL = 0.05


def _loglik_checkpointed(params, inputs, pose0, std0, n_max, options=KNOWN, chunk=CHUNK):
    """Per-log total innovation log-likelihood (``options``: known association), by
    :func:`jaxslam.ekf.run_filter` in ``jax.checkpoint`` segments of ``chunk`` steps keeping
    each step's log-likelihood only: reverse mode through it costs a few filter passes
    whatever the number of parameters (forward mode cost one per parameter). ``n_max``: the
    landmark slots, or a :func:`slot_plan` (the belief padded to the next piece's slots
    between pieces: the same likelihood, each piece at the cost of its own capacity)."""
    steps = inputs.dt.shape[1]
    plan = ((steps, n_max),) if isinstance(n_max, int) else tuple(n_max)
    if plan[-1][0] != steps:
        raise ValueError(f"the slot plan ends at step {plan[-1][0]}, the inputs at {steps}")

    def one(inp, p0, s0):
        belief = init_belief(
            p0, s0, plan[0][1], dtype=p0.dtype, model=options.model, noise=params.noise
        )
        total, start = jnp.zeros((), p0.dtype), 0
        for stop, slots in plan:  # a few capacity rungs (static), not a loop over time
            belief = capacity.resize(belief, slots)
            piece = jax.tree.map(lambda a, start=start, stop=stop: a[start:stop], inp)
            belief, ll = run_filter(
                params, belief, piece, options, observe=LOGLIK, checkpoint=chunk
            )
            total, start = total + jnp.sum(ll), stop
        return total

    return jax.vmap(one)(inputs, pose0, std0)


def _nll(theta, params, inputs, pose0, std0, n_max, options=KNOWN):
    """Total negative log-likelihood over the logs (known association, no tentative drops, no
    compass/DVL outlier gate: a gate would truncate the likelihood it maximizes). ``theta``:
    the log standard deviations of :func:`fitted_names` (its length says whether the heading
    noise from turns is among them)."""
    noise = noise_of(theta, params.noise, fitted_names(options, theta.shape[0]))
    return _nll_at(params._replace(noise=noise), inputs, pose0, std0, n_max, options)


def _nll_at(params, inputs, pose0, std0, n_max, options=KNOWN):
    """:func:`_nll` at the noise of ``params`` as it is."""
    dtype = pose0.dtype
    p = params._replace(tentative_window=jnp.zeros((), dtype), nav_gate_prob=jnp.ones((), dtype))
    return -jnp.sum(_loglik_checkpointed(p, inputs, pose0, std0, n_max, options))


@partial(jax.jit, static_argnames=("n_max", "options"))
def _value_and_grad(theta, params, inputs, pose0, std0, n_max, options=KNOWN):
    return jax.value_and_grad(_nll)(theta, params, inputs, pose0, std0, n_max, options)


def _fd_hessian(
    theta, args, n_max, free, options=KNOWN, step: float = 1e-4, grad0=None
) -> np.ndarray:
    """Hessian of the negative log-likelihood by central differences of its exact
    (reverse-mode) gradient, in the free coordinates; with ``grad0`` (the gradient at
    ``theta``), forward differences from it instead: one gradient per free coordinate, not two,
    with an O(step) relative error (1e-4: far below what a standard error is quoted to). It reuses
    the compiled gradient: compiling a second-order program through the filter took minutes
    and aborted XLA under memory pressure on a 2-core CI machine."""
    n = theta.shape[0]
    hess = np.zeros((n, n))
    for j in np.flatnonzero(free):
        e = jnp.zeros(n, theta.dtype).at[j].set(step)
        g_plus = np.asarray(_value_and_grad(theta + e, *args, n_max, options)[1])
        if grad0 is None:
            g_minus = np.asarray(_value_and_grad(theta - e, *args, n_max, options)[1])
            hess[:, j] = (g_plus - g_minus) / (2 * step)
        else:
            hess[:, j] = (g_plus - np.asarray(grad0)) / step
    return 0.5 * (hess + hess.T)


def whitening(hess: np.ndarray, free: np.ndarray, floor: float = 1e-9) -> np.ndarray:
    """``W`` with ``W' H W = I`` on the free coordinates of the Hessian ``H`` (the identity on
    the others): the coordinates ``y`` of ``theta = theta0 + W y`` are in standard errors,
    and BFGS started there with the identity starts with the true curvature. ``H`` is made
    positive definite first (absolute eigenvalues, at least ``floor`` times the largest): far
    from the optimum the likelihood need not be convex."""
    n = hess.shape[0]
    w = np.eye(n)
    idx = np.flatnonzero(free)
    if idx.size == 0:
        return w
    sub = hess[np.ix_(idx, idx)]
    if not np.all(np.isfinite(sub)):
        return w
    lam, vec = np.linalg.eigh(0.5 * (sub + sub.T))
    lam = np.abs(lam)
    lam = np.maximum(lam, floor * max(float(lam.max()), 1e-300))
    w[np.ix_(idx, idx)] = vec / np.sqrt(lam)
    return w


def rewhitening(whiten: np.ndarray, hessian: np.ndarray, free: np.ndarray) -> np.ndarray:
    """The whitening for the next round from this one's ``whiten`` and the Hessian BFGS learnt
    in its coordinates ``y`` (``u = u0 + whiten @ y``): ``whiten @ whitening(hessian)``, so
    that in the new coordinates that Hessian is the identity: the next round (the same
    likelihood with a few labels changed) starts with the curvature the last one ended with.
    A non-finite Hessian (a failed round) keeps ``whiten``."""
    return np.asarray(whiten, float) @ whitening(np.asarray(hessian, float), free, floor=1e-12)


class _WhitenedBFGS(optx.BFGS):
    """optimistix's BFGS that also stops where the gradient in the whitened coordinates is
    below ``atol`` (there a gradient is the distance to the optimum in standard errors, to
    the accuracy of the whitening). At the optimum to rounding every trial step changes the
    -loglik by rounding noise only; a trust region rejects it, and the solver's own test,
    made on accepted steps, never came (a 40 s log ran to 100 steps there)."""

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        small = jnp.logical_not(state.first_step) & (
            jnp.max(jnp.abs(state.f_info.grad)) < self.atol
        )
        return done | small, result


def _solver(tol: float, verbose: bool, dtype) -> optx.AbstractMinimiser:
    """BFGS (:class:`_WhitenedBFGS`) with a trust region (classical radius updates, dogleg
    steps) instead of optimistix's default backtracking line search: near the optimum of a
    round that starts from the last round's curvature it stops in a few steps where the line
    search kept halving (on a 200 s log: 4 steps a round against 8-20). ``rtol``: a few ulps
    of the -loglik (float32 resolves it to about 1e-3 nats only); ``atol``: ``tol``."""
    bfgs = _WhitenedBFGS(
        rtol=10 * float(jnp.finfo(dtype).eps), atol=tol, use_inverse=False, verbose=verbose
    )
    return eqx.tree_at(
        lambda b: (b.descent, b.search),
        bfgs,
        (optx.DoglegDescent(), optx.ClassicalTrustRegion()),
    )


@partial(jax.jit, static_argnames=("n_max", "max_steps", "tol", "verbose", "options"))
def _fit_round(
    theta0,
    free,
    floor,
    whiten,
    args,
    n_max,
    max_steps,
    tol,
    verbose=False,
    options=KNOWN,
):
    """BFGS on the free log standard deviations (the others held at ``theta0``), each kept
    above its ``floor`` by ``theta = floor + softplus(u - floor)``: where the likelihood keeps
    rising as a sigma goes to zero (a reading smoother than the model says, e.g. an AHRS
    heading that is itself a filter output), the search stops there instead of running off
    to minus infinity. Far above the floor the map is the identity. The search runs in the
    coordinates ``y`` of ``u = u0 + whiten @ y`` (:func:`whitening` of a Hessian: standard
    errors) and stops when a step moves ``y`` by less than ``tol`` (standard errors) and the
    negative log-likelihood by less than ``tol`` (nats), or where the gradient in ``y`` is
    below ``tol`` (:class:`_WhitenedBFGS`). ``args``: ``(params, inputs, pose0,
    std0)`` of :func:`_nll`. Returns ``theta``, the -loglik there, the steps, optimistix's
    result code and the Hessian BFGS learnt in ``y`` (for :func:`rewhitening`)."""

    # the held coordinates may be -inf (a noise that starts at exactly 0 stays 0): the
    # optimiser's own variables are finite there, and unused
    floor_u = jnp.where(free, floor, 0.0)

    def theta_of_u(u):
        return floor_u + jax.nn.softplus(u - floor_u)

    def nll_theta(theta):
        return _nll(jnp.where(free, theta, theta0), *args, n_max, options)

    start = jnp.where(free, theta0, 1.0)
    u0 = floor_u + jnp.log(jnp.expm1(jnp.maximum(start - floor_u, 1e-6)))

    def u_of_y(y):
        return u0 + whiten @ y

    sol = optx.minimise(
        lambda y, args: nll_theta(theta_of_u(u_of_y(y))),
        _solver(tol, verbose, u0.dtype),
        jnp.zeros_like(u0),
        max_steps=max_steps,
        throw=False,
    )
    theta = jnp.where(free, theta_of_u(u_of_y(sol.value)), theta0)
    hessian = sol.state.f_info.hessian.as_matrix()
    return theta, nll_theta(theta), sol.stats["num_steps"], sol.result._value, hessian


_RESULT_NAMES = {int(item._value): name for name, item in optx.RESULTS._name_to_item.items()}


def bfgs_outcome(code: int, steps: int, max_steps: int) -> dict:
    """A round's BFGS outcome from optimistix's result code: ``converged`` (the tolerances were
    met), ``steps`` used of ``max_steps``, the result's ``result`` name and ``message``."""
    code = int(code)
    message = " ".join(optx.RESULTS._index_to_message[code].split())
    return {
        "converged": code == int(optx.RESULTS.successful._value),
        "steps": int(steps),
        "max_steps": int(max_steps),
        "result": _RESULT_NAMES.get(code, str(code)),
        "message": message or "converged",
    }


class NoiseFit(NamedTuple):
    """The fitted noise, its estimates and standard errors, and how the fit went."""

    noise: NoiseParams
    estimate: dict[str, float]  # standard deviation per fitted name (names_for the model)
    std_error: dict[str, float | None]  # None: not identifiable from these logs
    identifiable: dict[str, bool]  # False: no reading depends on it, or it is at its floor
    at_floor: dict[str, bool]  # pushed to FLOOR_RATIO below its start: indistinguishable from 0
    negloglik: float
    start_negloglik: float
    rounds: int  # association rounds
    labels_converged: bool
    steps: int  # BFGS steps of the last round
    bfgs: list[dict]  # per association round: bfgs_outcome (the last is the estimate's)
    nis: dict  # NIS check of the refitted filter per sensor group
    labels: np.ndarray | None = None  # (L, T, M) the return labels of the last round
    # gradients of the -loglik the fit computed (reverse-mode passes through the filter, each
    # about the cost of a few filter passes): BFGS steps, round starts, the two Hessians
    gradients: int = 0


def _nis_pass(params, inputs, pose0, std0, n_max, options=KNOWN):
    out = _filter_logs(params, inputs, pose0, std0, n_max, options)
    return out.nis_nav, out.dof_nav, out.nis_sonar, out.dof_sonar


def nis_check(prep: Prepared, labels, cfg: Config, noise: NoiseParams) -> dict:
    """Summed NIS per sensor group against the 95 % chi-square interval of its total dof."""
    dtype = _dtype(cfg)
    params = cfg.filter_params(dtype)._replace(
        noise=noise, tentative_window=jnp.asarray(0.0, dtype), nav_gate_prob=jnp.asarray(1.0, dtype)
    )
    nn, dn, ns, ds = (
        np.asarray(a)
        for a in _nis_pass(
            params,
            labelled_inputs(prep, labels),
            jnp.asarray(prep.pose0, dtype),
            jnp.asarray(prep.std0, dtype),
            labelled_slots(labels),
            known_options(cfg),
        )
    )
    out = {}
    for name, nis, dof in (("navigation", nn, dn), ("sonar", ns, ds)):
        total, k = float(np.sum(nis)), int(np.sum(dof))
        if k == 0:
            out[name] = {"dof": 0, "nis": 0.0, "interval": None, "inside": None}
            continue
        lo, hi = chi2_interval(k)
        out[name] = {
            "dof": k,
            "nis": total,
            "mean_nis_per_dof": total / k,
            "interval": [lo, hi],
            "inside": bool(lo <= total <= hi),
        }
    return out


def fit_noise(
    logs: list[MissionLog],
    cfg: Config,
    *,
    max_rounds: int = 4,
    max_steps: int = 100,
    tol: float = 1e-3,
    progress: Callable[[str], None] | None = None,
    verbose: bool = False,
    phase: Callable[[str, int], None] | None = None,
) -> NoiseFit:
    """Fit the noise standard deviations of :func:`names_for` (the config's model) to ``logs``
    (``cfg``: a :class:`jaxslam.config.Config`; its noise is the starting point). ``verbose``
    prints every BFGS step (optimistix). ``progress`` gets a line after each round; ``phase``
    what runs next (association, a BFGS round, the standard errors) and the stages done so far
    (``max_rounds + 1`` in all: the rounds, then the standard errors), for a progress report
    that keeps printing while a round (minutes, compilation included) runs.

    BFGS runs in coordinates whitened by a forward-difference Hessian at the start (one
    gradient per fitted parameter, :func:`whitening`): it starts with the curvature instead of
    learning it, and a round ends when a step moves the estimate by less than ``tol`` standard
    errors and the negative log-likelihood by less than ``tol`` nats. The rounds whose labels
    are about to change stop at :data:`COARSE_TOL` instead; when a round's labels hold, the
    next refits them to ``tol`` (a round too). Each round starts with the curvature BFGS
    learnt in the one before (:func:`rewhitening`). The standard errors come from a
    forward-difference Hessian of the gradient at the estimate."""
    say = progress or (lambda s: None)
    doing = phase or (lambda s, done: None)
    dtype = _dtype(cfg)
    prep = prepare(logs, cfg)
    params = cfg.filter_params(dtype)
    pose0 = jnp.asarray(prep.pose0, dtype)
    std0 = jnp.asarray(prep.std0, dtype)
    known = known_options(cfg)
    names = names_for(known.model, known.sonar_model, turn=cfg.noise.heading_turn_std > 0)
    theta = jnp.asarray(theta_of(params.noise, names), dtype)
    floor = theta - math.log(FLOOR_RATIO)
    is_dof = jnp.asarray([n in SONAR_PARAMETERS for n in names])
    floor = jnp.where(is_dof, _LOG_DOF[0], floor)
    doing("association (labels from the starting noise)", 0)
    labels = canonical(associate(prep, cfg, params.noise))
    start_nll = None
    converged = False
    rounds = 0
    steps = 0
    outcomes = []
    free = np.ones(len(names), bool)
    args = None
    whiten = None
    gradients = 0
    polish = False  # True: the labels held last round; this one refits them to ``tol``
    for rounds in range(1, max_rounds + 1):
        # the rounds before the labels settle stop at the coarse tolerance (their labels are
        # about to change, and with them the optimum); the last one at ``tol``
        round_tol = tol if (polish or rounds == max_rounds) else max(tol, COARSE_TOL)
        if args is None:  # new labels (a polishing round keeps the last round's)
            args = (params, labelled_inputs(prep, labels), pose0, std0)
            n_max = slot_plan(labels)
        bfgs_phase = f"round {rounds}: BFGS, at most {max_steps} steps"
        doing(bfgs_phase, rounds - 1)
        if not polish:
            value, grad = _value_and_grad(theta, *args, n_max, known)
            gradients += 1
        if start_nll is None:
            start_nll = float(value)
            # exactly zero at the start: no reading depends on the parameter; a noise that
            # starts at exactly 0 (e.g. the walk of a constant bias) is held at 0
            free = np.abs(np.asarray(grad)) > 1e-12 * (1.0 + abs(float(value)))
            free &= np.isfinite(np.asarray(theta))
        if whiten is None:
            doing("preconditioner (forward-difference Hessian at the start)", rounds - 1)
            hess0 = _fd_hessian(theta, args, n_max, free, known, grad0=grad)
            gradients += int(free.sum())
            whiten = whitening(hess0, free)
            doing(bfgs_phase, rounds - 1)
        theta, final, n_steps, code, hessian = _fit_round(
            theta,
            jnp.asarray(free),
            floor,
            jnp.asarray(whiten, dtype),
            args,
            n_max,
            max_steps,
            round_tol,
            verbose,
            known,
        )
        steps = int(n_steps)
        gradients += steps
        whiten = rewhitening(whiten, np.asarray(hessian), free)
        outcomes.append(bfgs_outcome(code, steps, max_steps))
        stopped = "" if outcomes[-1]["converged"] else f" (not converged: {outcomes[-1]['result']})"
        say(
            f"round {rounds}: -loglik {float(value):.3f} -> {float(final):.3f} in {steps} BFGS "
            f"steps{stopped}"
        )
        value = final
        doing(f"round {rounds}: association with the fitted noise", rounds - 1)
        new_labels = canonical(associate(prep, cfg, noise_of(theta, params.noise, names)))
        if np.array_equal(new_labels, labels):
            if round_tol == tol:
                converged = True
                break
            polish = True
            say(f"round {rounds}: the labels held; refitting to {tol:g} standard errors")
            continue
        polish = False
        changed = int(np.sum(new_labels != labels))
        say(f"round {rounds}: {changed} return labels changed; refitting")
        labels = new_labels
        args = None
    doing("standard errors (finite-difference Hessian)", max_rounds)
    if args is None:  # the labels changed in the last round: score them
        args = (params, labelled_inputs(prep, labels), pose0, std0)
        n_max = slot_plan(labels)
    final, grad = _value_and_grad(theta, *args, n_max, known)
    final = float(final)
    gradients += 1
    at_floor = free & (np.asarray(theta) < np.asarray(floor) + math.log(2.0))
    if at_floor.any():
        say(
            "at the floor (the logs cannot tell it from zero): "
            + ", ".join(n for n, f in zip(names, at_floor, strict=True) if f)
        )
    free = free & ~at_floor  # the Hessian there says nothing about a standard error
    # forward differences from the gradient at the estimate: one gradient per parameter; the
    # O(step) = 1e-4 relative error is far below what a standard error is quoted to
    hess = _fd_hessian(theta, args, n_max, free, known, grad0=grad)
    gradients += int(free.sum())
    se_theta = np.full(len(names), np.nan)
    sub = hess[np.ix_(free, free)]
    try:
        diag = np.diag(np.linalg.inv(sub))
        se_theta[np.flatnonzero(free)] = np.where(diag > 0, np.sqrt(np.abs(diag)), np.nan)
    except np.linalg.LinAlgError:
        pass
    # a dof beyond the config's range is the Gaussian to many digits: written at the limit
    theta = jnp.where(is_dof, jnp.minimum(theta, _LOG_DOF[1]), theta)
    sig = np.exp(np.asarray(theta, float))
    noise = noise_of(theta, params.noise, names)
    return NoiseFit(
        noise=noise,
        estimate={n: float(s) for n, s in zip(names, sig, strict=True)},
        std_error={
            n: (float(s * e) if f and np.isfinite(e) else None)
            for n, s, e, f in zip(names, sig, se_theta, free, strict=True)
        },
        identifiable={n: bool(f) for n, f in zip(names, free, strict=True)},
        at_floor={n: bool(f) for n, f in zip(names, at_floor, strict=True)},
        negloglik=final,
        start_negloglik=start_nll,
        rounds=rounds,
        labels_converged=converged,
        steps=steps,
        bfgs=outcomes,
        nis=nis_check(prep, labels, cfg, noise),
        labels=labels,
        gradients=gradients,
    )


_nll_at_jit = jax.jit(_nll_at, static_argnames=("n_max", "options"))


def _model_nll(prep: Prepared, labels, cfg: Config, noise: NoiseParams) -> float:
    """The negative log-likelihood of the fit (:func:`_nll`) of ``cfg``'s model at ``noise``
    (a :class:`NoiseParams`, used as it is) with the return ``labels``."""
    dtype = _dtype(cfg)
    params = cfg.filter_params(dtype)._replace(
        noise=jax.tree.map(partial(jnp.asarray, dtype=dtype), noise)
    )
    args = (params, labelled_inputs(prep, labels), jnp.asarray(prep.pose0, dtype))
    std0 = jnp.asarray(prep.std0, dtype)
    return float(_nll_at_jit(*args, std0, labelled_slots(labels), known_options(cfg)))


def bias_state_tests(
    logs: list[MissionLog],
    cfg: Config,
    noise: NoiseParams,
    *,
    labels: np.ndarray | None = None,
    level: float = 0.05,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict]:
    """Whether ``logs`` support each bias state that ``cfg``'s model enables, at the fitted
    ``noise`` (e.g. :attr:`NoiseFit.noise`): per state the likelihood-ratio statistic
    ``lr = 2 (nll without it - nll with it)`` against ``threshold``, the chi-square quantile
    at ``1 - level`` with ``dof`` = the state's noise parameters not held at zero; ``supported``
    when ``lr`` exceeds it (and ``p_value``). A state switched off is the state with zero
    initial std and zero walk, so the models are nested. Both likelihoods use the same return
    labels (``labels``, e.g. :attr:`NoiseFit.labels`; default: one association pass with
    ``noise`` and the full model) and every other noise as fitted: the state's absence is not
    refitted, so ``lr`` is an upper bound on the profile likelihood ratio and a state found
    unsupported is unsupported. (Under the null the zero variance lies on the boundary, where
    the statistic is a mixture of chi-squares with fewer dof: the quantile of ``dof`` asks for
    more than that mixture would.) A filter whose bias noise was fitted keeps its prior on an
    unsupported state and pays for it in accuracy (docs/bias-states.md): switch it off."""
    import jax.scipy.special as jsp

    from jaxslam.stats import chi2_ppf

    say = progress or (lambda s: None)
    known = known_options(cfg)
    states = [
        s
        for s in ("gyro_bias", "compass_bias", "dvl_scale", "dvl_misalignment")
        if getattr(known.model, s, False)
    ]
    if not states:
        return {}
    prep = prepare(logs, cfg)
    if labels is None:
        labels = canonical(associate(prep, cfg, noise))
    full = _model_nll(prep, labels, cfg, noise)
    out = {}
    for state in states:
        names = [n for n, (_, _, s) in BIAS_PARAMETERS.items() if s == state]
        dof = sum(np.isfinite(theta_of(noise, tuple(names))).tolist())
        if dof == 0:  # held at zero: the state is the paper model's already
            continue
        say(f"likelihood without {state}")
        without = cfg.updated({"model": {state: False}}, f"{state} off")
        lr = 2.0 * (_model_nll(prep, labels, without, noise) - full)
        threshold = chi2_ppf(1.0 - level, dof)
        p_value = float(jsp.gammaincc(dof / 2.0, max(lr, 0.0) / 2.0))
        out[state] = {
            "lr": float(lr),
            "dof": int(dof),
            "threshold": float(threshold),
            "p_value": p_value,
            "supported": bool(lr > threshold),
        }
    return out
