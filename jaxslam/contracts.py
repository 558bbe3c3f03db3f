"""The contracts between the layers: what the filter takes and gives, and its status codes.

Every layer imports these from here: the simulator and the gridder build :class:`StepInputs`
(with :func:`step_inputs`) without importing the filter; the filter, the loop detector, the
Monte-Carlo driver and the writers read :class:`StepOutputs`, :class:`Assoc` and
:class:`RESULTS`. This module depends on nothing in the package.
"""

from __future__ import annotations

import dataclasses
from enum import IntEnum, IntFlag
from typing import NamedTuple

import jax
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxslam.defaults import ASSOCIATION as _A
from jaxslam.defaults import DETECTOR as _D
from jaxslam.defaults import FILTER as _F
from jaxslam.defaults import SONAR as _S
from jaxslam.defaults import SONAR_ITERATIONS as _SONAR_ITERATIONS

# ---------------------------------------------------------------------------------------------
# Status codes


# `jaxslam run`'s exit status when sonar returns were lost because the map was full (all
# filter.n_max landmark slots used): the outputs are written, but the result is incomplete.
EXIT_MAP_FULL = 3


class Assoc(IntEnum):
    """What happened to a sonar return slot in one step."""

    NONE = 0  # empty slot (no return)
    FUSED = 1  # fused with an existing landmark
    NEW = 2  # started a new landmark
    REJECTED = 3  # ambiguous (between the gates), clutter or duplicate (known mode)
    MAP_FULL = 4  # would start a landmark but all N_max slots are used (the map is full)
    INVALID = 5  # non-finite or non-positive reading, skipped


class RESULTS(IntFlag):
    """Status bits of a belief (sticky over a run): 0 means nothing went wrong.

    - ``UPDATE_FAILED``: an innovation covariance was not positive definite or a gain not
      finite; that update was skipped.
    - ``LANDMARK_OVERFLOW``: a return would have started a landmark but all N_max slots were
      used (a larger ``n_max``).
    - ``RETURN_OVERFLOW``: a step had more returns than M_max (counted by the gridder; a larger
      ``m_max``).
    - ``INVALID_PARAMS``: ``gate_prob`` or ``new_landmark_prob`` outside (0, 1), or
      ``nav_gate_prob`` outside (0, 1] (NaN included). Only traced parameters can get this
      far: concrete ones are refused with a ValueError by :func:`run_filter` and :func:`step`.

    :meth:`describe` names the bits of a status; ``run_filter(..., throw=True)`` raises a
    :class:`FilterError` with that text.
    """

    SUCCESSFUL = 0
    UPDATE_FAILED = 1  # innovation covariance not positive definite / non-finite gain: skipped
    LANDMARK_OVERFLOW = 2  # a return would have started a landmark but all N_max slots are used
    RETURN_OVERFLOW = 4  # a step had more returns than M_max (counted by the gridder)
    INVALID_PARAMS = 8  # a gate probability of traced params outside its range

    @classmethod
    def describe(cls, status) -> str:
        """The set bits of ``status`` by name and meaning, e.g. ``"RETURN_OVERFLOW (a step had
        more returns than M_max ...)"``; ``"SUCCESSFUL"`` for 0."""
        status = int(status)
        parts = [f"{bit.name} ({RESULT_MEANINGS[bit]})" for bit in cls if bit and status & bit]
        unknown = status & ~sum(int(b) for b in cls)
        if unknown:
            parts.append(f"unknown bits {unknown:#x}")
        return "; ".join(parts) or "SUCCESSFUL"


RESULT_MEANINGS = {
    RESULTS.UPDATE_FAILED: "an innovation covariance was not positive definite or a gain not "
    "finite: that update was skipped",
    RESULTS.LANDMARK_OVERFLOW: "a return would have started a landmark but all n_max slots were "
    "used: a larger n_max",
    RESULTS.RETURN_OVERFLOW: "a step had more returns than m_max: returns were dropped; a larger "
    "m_max",
    RESULTS.INVALID_PARAMS: "gate_prob or new_landmark_prob outside (0, 1), or nav_gate_prob "
    "outside (0, 1]",
}


class FilterError(RuntimeError):
    """Raised by ``run_filter(..., throw=True)`` when the final status is not SUCCESSFUL."""


# ---------------------------------------------------------------------------------------------
# The options that change the compiled program

ASSOCIATION_METHODS = ("nn", "icnn", "jcbb", "known")
JACOBIANS = ("standard", "fej")
ANCHORS = ("first", "nearest")
SONAR_MODELS = ("gaussian", "student_t")
# The bias states, in the order they follow the pose in the state vector (when enabled).
BIAS_STATES = ("gyro_bias", "compass_bias", "dvl_scale", "dvl_misalignment")


@dataclasses.dataclass(frozen=True)
class NavModel:
    """Which bias states augment the navigation state (the config's ``"model"`` section).

    The state vector is the pose ``[x, y, phi, vx, vy]``, then the enabled bias states in the
    order of :data:`BIAS_STATES`, then the landmarks:

    - ``gyro_bias`` ``b_w`` [rad/s]: the IMU's yaw rate is ``w - b_w`` in eq. (2);
    - ``compass_bias`` ``b_c`` [rad]: the compass reads ``phi + b_c`` (eq. 4);
    - ``dvl_scale`` ``s`` (unitless) and ``dvl_misalignment`` ``m`` [rad]: the DVL reads
      ``(1 + s) R(m) v`` for the body velocity ``v``. With either on, the velocity slots hold
      ``u = (1 + s) R(m) v`` (what the DVL sees; its update is linear), the position moves by
      ``R(phi) R(m)^T u / (1 + s)`` and ``u`` by the accelerometer (``jaxslam.models``), so
      the scale is observed through the position, not through the accelerometer.

    Each is a random walk (its density a field of :class:`jaxslam.ekf.NoiseParams`;
    ``dvl_misalignment`` is constant) with an initial standard deviation. All off (the
    default) is the paper's eq. (2)-(4) model, bit for bit.
    """

    compass_bias: bool = False
    dvl_scale: bool = False
    gyro_bias: bool = False
    dvl_misalignment: bool = False

    def __post_init__(self):
        for name in BIAS_STATES:
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"model.{name} must be true or false, got {getattr(self, name)!r}")

    @property
    def biases(self) -> tuple[str, ...]:
        """The enabled bias states, in state order."""
        return tuple(name for name in BIAS_STATES if getattr(self, name))

    @property
    def n_bias(self) -> int:
        """The number of bias states."""
        return len(self.biases)

    @property
    def nav_dim(self) -> int:
        """Pose plus bias states: the index of the first landmark coordinate."""
        return 5 + self.n_bias

    def index(self, name: str) -> int:
        """The state index of bias ``name`` (a ValueError if it is not enabled)."""
        if name not in self.biases:
            raise ValueError(f"bias state {name!r} is not enabled in this model {self.biases}")
        return 5 + self.biases.index(name)


@dataclasses.dataclass(frozen=True)
class FilterOptions:
    """Every setting that changes the filter's compiled program, in one frozen, hashable
    object: the filter's single static argument (a new value compiles anew; traced thresholds
    and noise levels live in :class:`jaxslam.ekf.FilterParams`).

    - ``association``: ``"nn"``, ``"icnn"``, ``"jcbb"`` or ``"known"`` (true ids);
    - ``jacobians``: ``"standard"`` (EKF) or ``"fej"`` (first-estimates Jacobians);
    - ``max_nodes``: JCBB hypotheses evaluated per step at most;
    - ``nav_gate_streak``: consecutive compass/DVL outlier-gate rejections of a sensor after
      which its readings are taken until one passes;
    - ``loop_gate``: the loop detector in ``gate`` mode (old landmarks fused only at a detected
      loop; its thresholds are traced ``DetectorParams``); ``False``: monitor mode;
    - ``anchor``, ``buffer``: the detector's rule-4 anchor (``"first"``: the paper;
      ``"nearest"``) and the number of anchor positions kept per landmark;
    - ``model``: the bias states of the navigation state (:class:`NavModel`; all off: the
      paper's model);
    - ``sonar_model``: ``"gaussian"`` (eq. 3) or ``"student_t"``: heavy-tailed returns, each
      weighted in the joint update by ``sonar_iterations`` variational-Bayes iterations, the
      gates at the Student-t quantiles (its dof is the traced ``NoiseParams.sonar_dof``);
    - ``exclusive_returns``: each landmark gives at most one return a step (a camera frame):
      a return left unpaired beside landmarks that other returns of the step took starts a
      landmark instead of being rejected as ambiguous (ICNN, JCBB);
    - ``checkpoint``: steps per ``jax.checkpoint`` segment of the scan (0: none), for reverse
      mode over long missions: the backward pass then keeps the belief at the segment
      boundaries and recomputes one segment at a time. The results do not depend on it.

    Pass it as ``run_filter(params, belief0, inputs, options)``; a field fails with a one-line
    ValueError or TypeError naming it.
    """

    association: str = _A["method"]
    jacobians: str = _F["jacobians"]
    max_nodes: int = _A["max_nodes"]
    nav_gate_streak: int = _A["nav_gate_streak"]
    loop_gate: bool = False
    anchor: str = _D["anchor"]
    buffer: int = _D["buffer"]
    checkpoint: int = 0
    model: NavModel = NavModel()
    sonar_model: str = _S["sonar_model"]
    sonar_iterations: int = _SONAR_ITERATIONS
    exclusive_returns: bool = _A["exclusive_returns"]

    def __post_init__(self):
        for name, allowed in (
            ("association", ASSOCIATION_METHODS),
            ("jacobians", JACOBIANS),
            ("anchor", ANCHORS),
            ("sonar_model", SONAR_MODELS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name, low in (
            ("max_nodes", 1),
            ("nav_gate_streak", 0),
            ("buffer", 1),
            ("checkpoint", 0),
            ("sonar_iterations", 0),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise TypeError(f"{name} must be a Python int (a static setting), got {v!r}")
            if v < low:
                raise ValueError(f"{name} must be at least {low}, got {v}")
            object.__setattr__(self, name, int(v))
        for name in ("loop_gate", "exclusive_returns"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not isinstance(self.model, NavModel):
            raise TypeError(f"model must be a jaxslam.NavModel, got {self.model!r}")

    def replace(self, **changes) -> FilterOptions:
        """A copy with ``changes`` (checked like the constructor)."""
        return dataclasses.replace(self, **changes)

    def dead_reckoning(self) -> FilterOptions:
        """The options of this filter's dead-reckoning twin (the same filter without sonar,
        :func:`jaxslam.ekf.no_sonar`): only what a run without returns depends on is kept
        (the navigation model, the Jacobians, the navigation gate, checkpointing), so that
        configs which differ in their sonar, association or loop settings share one
        dead-reckoning program."""
        return FilterOptions(
            association="nn",
            jacobians=self.jacobians,
            nav_gate_streak=self.nav_gate_streak,
            checkpoint=self.checkpoint,
            model=self.model,
        )


# ---------------------------------------------------------------------------------------------
# The filter's inputs and outputs


class StepInputs(NamedTuple):
    """One grid step (a leading time axis when passed to :func:`run_filter`).

    The step covers ``(t - dt, t]``: predict with ``control`` over ``dt``, then apply every
    reading stamped in the interval. Several readings of one nav sensor in a step are averaged
    by the gridder and their count is given, so the filter uses variance ``r**2 / count``.
    Padding steps have ``dt = 0`` and no readings: they leave the belief unchanged.
    """

    dt: Float[Array, ""]
    control: Float[Array, " 3"]
    compass: Float[Array, ""]
    compass_count: Int[Array, ""]
    dvl: Float[Array, " 2"]
    dvl_count: Int[Array, ""]
    sonar: Float[Array, "M 2"]  # [range, bearing]
    sonar_valid: Bool[Array, " M"]
    sonar_id: Int[Array, " M"]  # true identity, used only by association="known"; -1 unknown
    sonar_overflow: Int[Array, ""]  # returns of this step that did not fit into M slots
    # A position fix (GPS at the surface, USBL) in the log's metric frame: the mean of
    # fix_count fixes in the step, each with standard deviation fix_std [m] per axis.
    fix: Float[Array, " 2"]
    fix_std: Float[Array, ""]
    fix_count: Int[Array, ""]


class StepOutputs(NamedTuple):
    """What the filter gives per step (a leading time axis from :func:`jaxslam.ekf.run_filter`)."""

    t: Float[Array, ""]
    pose: Float[Array, " 5"]
    pose_cov: Float[Array, "5 5"]
    assoc_slot: Int[Array, " M"]  # landmark slot fused with or started, else -1
    assoc_uid: Int[Array, " M"]  # ... and that landmark's unique number (Belief.uid), else -1
    assoc_kind: Int[Array, " M"]  # Assoc codes
    assoc_nodes: Int[Array, ""]  # JCBB hypotheses evaluated this step
    assoc_first_t: Float[Array, " M"]  # first-observation time of each return's slot
    assoc_first_xy: Float[Array, "M 2"]  # ... and the estimated vehicle position then
    detect_xy: Float[Array, " 2"]  # estimated position before the sonar update (loop detector)
    loop_detected: Bool[Array, ""]  # a loop was detected (gate mode only; else False)
    nis_nav: Float[Array, ""]
    dof_nav: Int[Array, ""]
    nis_sonar: Float[Array, ""]
    dof_sonar: Int[Array, ""]
    nis_compass: Float[Array, ""]  # marginal NIS of the compass reading fused (0 if none)
    nis_dvl: Float[Array, ""]  # ... of the DVL reading (dof_dvl components)
    dof_compass: Int[Array, ""]
    dof_dvl: Int[Array, ""]
    nis_fix: Float[Array, ""]  # NIS of the position fix fused (0 if none)
    dof_fix: Int[Array, ""]
    bias: Float[Array, " B"]  # the bias states of options.model (B = 0 when all are off)
    bias_cov: Float[Array, "B B"]
    pose_bias_cov: Float[Array, "5 B"]  # their cross-covariance with the pose
    loglik: Float[Array, ""]  # innovation log-likelihood of this step's updates
    n_landmarks: Int[Array, ""]
    status: Int[Array, ""]


def refuse_unknown_keywords(function: str, given, known) -> None:
    """Raise a TypeError, worded as Python words it, naming the first of the keywords
    ``given`` (in sorted order) that is not one of ``known``, with the known ones."""
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise TypeError(
            f"{function}() got an unexpected keyword argument {unknown[0]!r} "
            f"(known: {', '.join(known)})"
        )


def step_inputs(dt, control, *, dtype=None, **readings) -> StepInputs:
    """The one constructor of :class:`StepInputs`, for one step or a leading time axis.

    ``readings``: any other fields of :class:`StepInputs` by name (``compass``,
    ``compass_count``, ``dvl``, ``dvl_count``, ``sonar``, ``sonar_valid``, ``sonar_id``,
    ``sonar_overflow``, ``fix``, ``fix_std``, ``fix_count``); an unknown name is a TypeError.
    ``dt`` sets the leading shape (``()`` for one step, ``(T,)`` for a mission). Missing
    readings default to none: a missing ``compass``/``dvl`` has count 0; a given one has count
    1 unless ``compass_count``/``dvl_count`` say otherwise. ``sonar`` (``(..., M, 2)`` range,
    bearing) defaults to no slots (``M = 0``); its ``sonar_valid`` to every slot, ``sonar_id``
    to -1 (unknown) and ``sonar_overflow`` to 0. A missing position ``fix`` (``(..., 2)``) has
    count 0 and ``fix_std`` 1; a given one count 1 unless ``fix_count`` says otherwise. Floats
    are cast to ``dtype`` (default: that of ``dt`` if floating, else float64 for numpy and
    JAX's default for JAX inputs), counts and ids to int32, masks to bool. Numpy in, numpy out
    (the gridder works on the host); any JAX array (or tracer) among the inputs gives JAX
    arrays.
    """
    refuse_unknown_keywords("step_inputs", readings, StepInputs._fields[2:])
    given = (dt, control, *readings.values())
    xp = jax.numpy if any(isinstance(a, jax.Array) for a in given) else np
    dt = xp.asarray(dt)
    if dtype is None:
        if xp.issubdtype(dt.dtype, xp.floating):
            dtype = dt.dtype
        else:
            dtype = xp.asarray(1.0).dtype
    lead = dt.shape

    def floats(a, shape):
        return xp.zeros(shape, dtype) if a is None else xp.asarray(a).astype(dtype)

    def ints(a, default):
        if a is None:
            return xp.full(lead, default, np.int32)
        return xp.asarray(a).astype(np.int32)

    r = readings.get
    sonar = floats(r("sonar"), (*lead, 0, 2))
    m = sonar.shape[-2]
    valid, ids, fix_std = r("sonar_valid"), r("sonar_id"), r("fix_std")
    return StepInputs(
        dt=dt.astype(dtype),
        control=floats(control, (*lead, 3)),
        compass=floats(r("compass"), lead),
        compass_count=ints(r("compass_count"), 0 if r("compass") is None else 1),
        dvl=floats(r("dvl"), (*lead, 2)),
        dvl_count=ints(r("dvl_count"), 0 if r("dvl") is None else 1),
        sonar=sonar,
        sonar_valid=xp.ones((*lead, m), bool) if valid is None else xp.asarray(valid, bool),
        sonar_id=(
            xp.full((*lead, m), -1, np.int32) if ids is None else xp.asarray(ids).astype(np.int32)
        ),
        sonar_overflow=ints(r("sonar_overflow"), 0),
        fix=floats(r("fix"), (*lead, 2)),
        fix_std=xp.ones(lead, dtype) if fix_std is None else xp.asarray(fix_std).astype(dtype),
        fix_count=ints(r("fix_count"), 0 if r("fix") is None else 1),
    )
