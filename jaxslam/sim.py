"""Mission simulator in JAX: scenarios, landmark fields, a mechanical-scanning sonar, IMU,
compass and DVL at their own rates, and the true loop events.

The vehicle path of a scenario is deterministic (driven by the controls of eq. 2 at about
1.5 m/s); everything random (landmarks, detections, clutter, sensor noise, realistic-mode
biases) comes from the PRNG key, so ``jax.vmap(simulate, (0, None, None))`` over keys yields
thousands of missions from one compiled call.

Time grid: ``t_k = k * dt``, ``k = 0..T``. Step ``k`` (1-based) covers ``(t_{k-1}, t_k]``:
the IMU sample at ``t_{k-1}`` is its control, and compass / DVL / sonar readings stamped
``t_k`` belong to it. This is the same gridding that :mod:`jaxslam.grid` applies to a log.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from jaxslam import models
from jaxslam.contracts import StepInputs, step_inputs

# Segments: ("straight", length_m) or ("turn", angle_deg (ccw positive), radius_m).
_SCENARIOS: dict[str, tuple] = {
    "no_loop": (
        ("straight", 250.0),
        ("turn", 60.0, 30.0),
        ("straight", 200.0),
        ("turn", -120.0, 30.0),
        ("straight", 250.0),
        ("turn", 60.0, 30.0),
        ("straight", 200.0),
    ),
    "one_loop": (
        ("straight", 300.0),
        ("turn", 90.0, 20.0),
        ("straight", 160.0),
        ("turn", 90.0, 20.0),
        ("straight", 300.0),
        ("turn", 90.0, 20.0),
        ("straight", 160.0),
        ("turn", 90.0, 20.0),
        ("straight", 150.0),
    ),
    "three_loops": (
        ("straight", 260.0),
        ("turn", 90.0, 20.0),
        ("straight", 110.0),
        ("turn", 90.0, 20.0),
        ("straight", 260.0),
        ("turn", 90.0, 20.0),
        ("straight", 110.0),
        ("turn", 90.0, 20.0),
        ("straight", 160.0),
        ("turn", 90.0, 20.0),
        ("straight", 160.0),
        ("turn", 90.0, 20.0),
        ("straight", 160.0),
        ("turn", 90.0, 20.0),
        ("straight", 160.0),
        ("turn", 90.0, 20.0),
        ("straight", 210.0),
        ("turn", 90.0, 20.0),
        ("straight", 60.0),
        ("turn", 90.0, 20.0),
        ("straight", 210.0),
        ("turn", 90.0, 20.0),
        ("straight", 60.0),
        ("turn", 90.0, 20.0),
        ("straight", 150.0),
    ),
    "lawnmower": (
        ("straight", 250.0),
        ("turn", 180.0, 20.0),
        ("straight", 250.0),
        ("turn", -180.0, 20.0),
        ("straight", 250.0),
        ("turn", 180.0, 20.0),
        ("straight", 250.0),
        ("turn", -180.0, 20.0),
        ("straight", 250.0),
        ("turn", 90.0, 20.0),
        ("turn", 90.0, 20.0),
        ("straight", 105.0),
        ("turn", 90.0, 20.0),
        ("straight", 230.0),
    ),
    "figure_eight": (
        ("straight", 30.0),
        ("turn", 360.0, 60.0),
        ("turn", -360.0, 60.0),
        ("turn", 360.0, 60.0),
        ("turn", -360.0, 60.0),
        ("straight", 30.0),
    ),
}

SCENARIOS = tuple(_SCENARIOS)
_STEP_BLOCK = 512  # simulator steps vectorized at once


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Simulator settings (hashable). The compiled simulator (:func:`simulate_jit`,
    :func:`simulate_batch`) is keyed by the settings that shape the mission (path, landmark
    field, sonar geometry, sensor rates, slots, modes); the noise levels
    (:data:`NOISE_FIELDS`) are traced, so configs that differ only in them share one
    program."""

    dt: float = 0.1  # grid step = IMU period [s]
    speed: float = 1.5  # cruise speed [m/s]
    start_speed: float = 0.5  # the vehicle accelerates from this to `speed` at 0.1 m/s^2
    # landmark field
    landmark_spacing: float = 20.0  # one landmark per this many metres of path
    corridor: float = 30.0  # landmarks lie up to this far either side of the path [m]
    min_offset: float = 3.0  # ... and at least this far [m]
    # mechanical scanning forward-looking sonar
    sonar_fov_deg: float = 60.0  # sector is +-fov
    sonar_scan_rate_deg: float = 60.0  # beam sweep rate [deg/s]
    sonar_beam_deg: float = 3.0  # beam width
    sonar_min_range: float = 1.0
    sonar_max_range: float = 40.0
    p_detect: float = 0.9
    clutter_rate: float = 0.2  # clutter returns per second
    sigma_range: float = 0.5
    sigma_bearing_deg: float = 1.0
    m_max: int = 4  # return slots per step
    max_duration: float | None = None  # cut the scenario after this many seconds (None: whole)
    clutter_slots: int = 2
    # IMU (white noise per sample)
    sigma_acc: float = 0.01  # [m/s^2]
    sigma_gyro: float = 0.002  # [rad/s]
    # compass and DVL
    compass_rate: float = 5.0  # [Hz]
    sigma_compass_deg: float = 1.0
    dvl_rate: float = 2.0
    sigma_dvl: float = 0.02  # [m/s]
    # realistic mode: what eq. (4) leaves out
    realistic: bool = False
    compass_bias_deg: float = 2.0  # std of the initial bias
    compass_bias_walk_deg: float = 0.05  # bias random walk [deg / sqrt(s)]
    dvl_scale_std: float = 0.02  # std of the DVL scale error
    gyro_bias_deg_s: float = 0.05  # std of the initial gyro (yaw-rate) bias [deg/s]
    gyro_bias_walk_deg_s: float = 0.002  # gyro bias random walk [deg/s / sqrt(s)]
    # position fixes (GPS at the surface, USBL), in any mode: one every fix_interval seconds
    # (0: none) with standard deviation fix_std [m] per axis, up to fix_until seconds (None:
    # the whole mission)
    fix_interval: float = 0.0
    fix_std: float = 1.0
    fix_until: float | None = None
    # truth loop events
    r_gt: float = 8.0
    l_min: float = 120.0
    loop_gap: float = 20.0

    def __post_init__(self):
        positive = (
            "dt",
            "speed",
            "landmark_spacing",
            "corridor",
            "sonar_fov_deg",
            "sonar_scan_rate_deg",
            "sonar_beam_deg",
            "sonar_max_range",
            "sigma_range",
            "sigma_bearing_deg",
            "compass_rate",
            "dvl_rate",
            "r_gt",
            "l_min",
            "loop_gap",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"'{name}' must be positive, got {getattr(self, name)!r}")
        non_negative = (
            "start_speed",
            "min_offset",
            "sonar_min_range",
            "clutter_rate",
            "sigma_acc",
            "sigma_gyro",
            "sigma_compass_deg",
            "sigma_dvl",
            "compass_bias_deg",
            "compass_bias_walk_deg",
            "dvl_scale_std",
            "gyro_bias_deg_s",
            "gyro_bias_walk_deg_s",
            "fix_interval",
        )
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ValueError(f"'{name}' must be non-negative, got {getattr(self, name)!r}")
        if not 0 <= self.p_detect <= 1:
            raise ValueError(f"'p_detect' must lie in [0, 1], got {self.p_detect!r}")
        if self.m_max < 1 or self.clutter_slots < 0:
            raise ValueError("'m_max' must be at least 1 and 'clutter_slots' non-negative")
        if self.start_speed > self.speed:
            raise ValueError("'start_speed' must not exceed 'speed'")
        if self.min_offset > self.corridor or self.sonar_min_range >= self.sonar_max_range:
            raise ValueError("need min_offset <= corridor and sonar_min_range < sonar_max_range")
        if self.max_duration is not None and not self.max_duration > 0:
            raise ValueError(f"'max_duration' must be positive, got {self.max_duration!r}")
        self._check_fixes()

    def _check_fixes(self):
        """The position-fix settings (at most one fix per step: the gridder's convention)."""
        if not (math.isfinite(self.fix_std) and self.fix_std > 0):
            raise ValueError(f"'fix_std' must be positive, got {self.fix_std!r}")
        if 0 < self.fix_interval < self.dt or not math.isfinite(self.fix_interval):
            raise ValueError(
                f"'fix_interval' must be 0 (no fixes) or at least 'dt' ({self.dt!r}) seconds, "
                f"got {self.fix_interval!r}"
            )
        if self.fix_until is not None and not self.fix_until >= 0:
            raise ValueError(f"'fix_until' must be non-negative or null, got {self.fix_until!r}")

    def replace(self, **kw) -> SimConfig:
        """A copy with the fields in ``kw`` changed."""
        return dataclasses.replace(self, **kw)


class TruePath(NamedTuple):
    """A deterministic true path on the grid (numpy)."""

    t: np.ndarray  # (T+1,)
    pose: np.ndarray  # (T+1, 5) true state
    control: np.ndarray  # (T, 3) true controls of each step
    path_length: np.ndarray  # (T+1,) cumulative distance travelled


def path_of(name: str, config: SimConfig) -> TruePath:
    """The true path of ``name`` under ``config`` (cut to ``config.max_duration``)."""
    return scenario_path(name, config.dt, config.speed, config.start_speed, config.max_duration)


@functools.lru_cache(maxsize=64)
def scenario_path(
    name: str,
    dt: float = 0.1,
    speed: float = 1.5,
    start_speed: float = 0.5,
    max_duration: float | None = None,
) -> TruePath:
    """Integrate eq. (2) (noise-free) along the scenario's segments."""
    if name not in _SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    controls = []
    accel = 0.1
    n_acc = int(round((speed - start_speed) / accel / dt))
    controls += [(accel, 0.0, 0.0)] * n_acc
    for seg in _SCENARIOS[name]:
        if seg[0] == "straight":
            n = max(1, int(round(seg[1] / (speed * dt))))
            controls += [(0.0, 0.0, 0.0)] * n
        else:
            angle = math.radians(seg[1])
            n = max(1, int(round(abs(angle) * seg[2] / (speed * dt))))
            controls += [(0.0, 0.0, angle / (n * dt))] * n
    if max_duration is not None:
        controls = controls[: max(1, int(round(max_duration / dt)))]
    control = np.asarray(controls)
    pose = np.zeros((len(controls) + 1, 5))
    pose[0] = [0.0, 0.0, 0.0, start_speed, 0.0]
    for k, (ax, ay, w) in enumerate(control):
        x, y, phi, vx, vy = pose[k]
        sx, sy = vx * dt + 0.5 * ax * dt * dt, vy * dt + 0.5 * ay * dt * dt
        c, s = math.cos(phi), math.sin(phi)
        pose[k + 1] = [x + sx * c - sy * s, y + sx * s + sy * c, phi + w * dt, vx + ax * dt, vy]
    pose[:, 2] = (pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
    steps = np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1)
    return TruePath(
        t=np.arange(len(pose)) * dt,
        pose=pose,
        control=control,
        path_length=np.concatenate([[0.0], np.cumsum(steps)]),
    )


class SimMission(NamedTuple):
    """One simulated mission (a leading batch axis when vmapped)."""

    inputs: StepInputs  # (T, ...) the filter's inputs (IMU, compass, DVL, sonar)
    t: Float[Array, " T"]  # end time of each step
    true_pose: Float[Array, "T 5"]  # truth at the end of each step
    initial_pose: Float[Array, " 5"]
    landmarks: Float[Array, "L 2"]
    # Realistic mode's sensor errors (nominal: 0, 0 and 1), each in effect during step k:
    compass_bias: Float[Array, " T"]  # [rad] the compass reads phi + compass_bias[k]
    dvl_scale: Float[Array, ""]  # the DVL reads dvl_scale * v (the filter's state 1 + s)
    gyro_bias: Float[Array, " T"]  # [rad/s] the IMU reads w + gyro_bias[k] (its control)


def n_landmarks(name: str, config: SimConfig) -> int:
    """The number of landmarks of scenario ``name``: one per ``landmark_spacing`` of path."""
    path = path_of(name, config)
    return max(1, int(round(path.path_length[-1] / config.landmark_spacing)))


def _beam_angle(t: ArrayLike, fov: float, rate: float) -> Array:
    """Triangular sweep between -fov and +fov."""
    period = 4 * fov / rate
    phase = (t % period) / period
    return fov * (4 * jnp.abs(phase - 0.5) - 1)


def _ticks(k: ArrayLike, dt: float, rate: float) -> Array:
    """Number of sensor ticks j / rate (j >= 1) in (0, k * dt], robust to rounding."""
    return jnp.floor(k * (dt * rate) + 1e-9)


def simulate(key: ArrayLike, scenario: str, config: SimConfig = SimConfig()) -> SimMission:
    """Draw one mission. Vmappable over ``key``; jit with ``scenario`` and ``config`` static."""
    dtype = jnp.asarray(1.0).dtype
    path = path_of(scenario, config)
    n_steps = path.control.shape[0]
    n_lm = n_landmarks(scenario, config)
    m, n_clutter = config.m_max, config.clutter_slots
    k_lm, k_side, k_off, k_steps, k_bias, k_scale = jax.random.split(key, 6)

    # Landmark field along the path.
    pose = jnp.asarray(path.pose, dtype)
    at = jax.random.randint(k_lm, (n_lm,), 0, n_steps + 1)
    side = jnp.where(jax.random.bernoulli(k_side, 0.5, (n_lm,)), 1.0, -1.0)
    offset = side * jax.random.uniform(k_off, (n_lm,), dtype, config.min_offset, config.corridor)
    normal = jnp.stack([-jnp.sin(pose[at, 2]), jnp.cos(pose[at, 2])], axis=1)
    landmarks = pose[at, :2] + offset[:, None] * normal

    fov = math.radians(config.sonar_fov_deg)
    rate = math.radians(config.sonar_scan_rate_deg)
    half_beam = 0.5 * math.radians(config.sonar_beam_deg)
    dt = config.dt

    # Realistic-mode sensor errors. The gyro bias and the fixes draw from keys folded out of
    # k_bias, so that the other draws (and nominal missions) stay what they were.
    bias_steps = jax.random.normal(k_bias, (n_steps + 1,), dtype)
    if config.realistic:
        walk = _radians(config.compass_bias_walk_deg) * math.sqrt(dt)
        bias = _radians(config.compass_bias_deg) * bias_steps[0] + walk * jnp.concatenate(
            [jnp.zeros(1, dtype), jnp.cumsum(bias_steps[1:-1])]
        )
        scale = 1.0 + config.dvl_scale_std * jax.random.normal(k_scale, (), dtype)
        gyro = _random_walk(
            jax.random.fold_in(k_bias, 1),
            n_steps,
            _radians(config.gyro_bias_deg_s),
            _radians(config.gyro_bias_walk_deg_s) * math.sqrt(dt),
            dtype,
        )
    else:
        bias = jnp.zeros(n_steps, dtype)
        scale = jnp.ones((), dtype)
        gyro = jnp.zeros(n_steps, dtype)
    fixes = _fixes(jax.random.fold_in(k_bias, 2), pose[1:, :2], config)

    def one_step(k, key):
        """Readings of step k+1 (covering (t_k, t_{k+1}]), k = 0..T-1."""
        ks = jax.random.split(key, 10)
        t_end = (k + 1) * dt
        truth = pose[k + 1]
        control = jnp.asarray(path.control, dtype)[k]
        imu = control + jnp.stack(
            [
                config.sigma_acc * jax.random.normal(ks[0], (), dtype),
                config.sigma_acc * jax.random.normal(ks[1], (), dtype),
                config.sigma_gyro * jax.random.normal(ks[2], (), dtype),
            ]
        )
        if config.realistic:
            imu = imu.at[2].add(gyro[k])
        # compass / DVL
        # A sensor at rate f fires in every step whose interval contains a tick j / f.
        has_compass = _ticks(k + 1, dt, config.compass_rate) > _ticks(k, dt, config.compass_rate)
        heading = models.wrap_angle(
            truth[2]
            + bias[k]
            + _radians(config.sigma_compass_deg) * jax.random.normal(ks[3], (), dtype)
        )
        has_dvl = _ticks(k + 1, dt, config.dvl_rate) > _ticks(k, dt, config.dvl_rate)
        dvl = scale * truth[3:5] + config.sigma_dvl * jax.random.normal(ks[4], (2,), dtype)
        # sonar: the beam sweeps [lo, hi] during the step
        t_start = k * dt
        beams = jnp.stack(
            [_beam_angle(t, fov, rate) for t in (t_start, 0.5 * (t_start + t_end), t_end)]
        )
        lo, hi = jnp.min(beams) - half_beam, jnp.max(beams) + half_beam
        rb = jax.vmap(models.sonar, (None, 0))(truth[:3], landmarks)
        seen = (
            (rb[:, 0] >= config.sonar_min_range)
            & (rb[:, 0] <= config.sonar_max_range)
            & (rb[:, 1] >= lo)
            & (rb[:, 1] <= hi)
            & jax.random.bernoulli(ks[5], config.p_detect, (n_lm,))
        )
        noise = (
            jax.random.normal(ks[6], (n_lm, 2), dtype)
            * jnp.stack([config.sigma_range, _radians(config.sigma_bearing_deg)]).astype(dtype)[
                None, :
            ]
        )
        z_lm = rb + noise
        z_lm = z_lm.at[:, 1].set(models.wrap_angle(z_lm[:, 1]))
        p_clutter = jnp.minimum(1.0, config.clutter_rate * dt / max(n_clutter, 1))
        clutter_on = jax.random.bernoulli(ks[7], p_clutter, (n_clutter,))
        z_clutter = jnp.stack(
            [
                jax.random.uniform(
                    ks[8], (n_clutter,), dtype, config.sonar_min_range, config.sonar_max_range
                ),
                lo + (hi - lo) * jax.random.uniform(ks[9], (n_clutter,), dtype),
            ],
            axis=1,
        )
        z_all = jnp.concatenate([z_lm, z_clutter])
        ok_all = jnp.concatenate([seen, clutter_on])
        id_all = jnp.concatenate([jnp.arange(n_lm), jnp.full(n_clutter, -1)]).astype(jnp.int32)
        order = jnp.argsort(~ok_all, stable=True)[:m]
        n_ok = jnp.sum(ok_all)
        return step_inputs(
            jnp.asarray(dt, dtype),
            imu,
            compass=heading,
            compass_count=has_compass.astype(jnp.int32),
            dvl=dvl,
            dvl_count=has_dvl.astype(jnp.int32),
            sonar=z_all[order],
            sonar_valid=ok_all[order],
            sonar_id=jnp.where(ok_all[order], id_all[order], -1),
            sonar_overflow=jnp.maximum(n_ok - m, 0).astype(jnp.int32),
        )

    keys = jax.random.split(k_steps, n_steps)
    # Steps in blocks: vectorized within a block, bounded memory (a block holds step x landmark
    # intermediates) so that thousands of missions fit in one vmapped call. Whole blocks only:
    # the last one is filled with copies of the last step (cut off below), because a partial
    # block would be a second copy of the step's program (twice the compile time).
    block = min(_STEP_BLOCK, n_steps)
    padded = block * -(-n_steps // block)
    last = jnp.minimum(jnp.arange(padded), n_steps - 1)
    inputs = jax.lax.map(lambda a: one_step(*a), (last, keys[last]), batch_size=block)
    inputs = jax.tree.map(lambda a: a[:n_steps], inputs)
    if fixes is not None:
        inputs = inputs._replace(fix=fixes[0], fix_std=fixes[1], fix_count=fixes[2])
    return SimMission(
        inputs=inputs,
        t=jnp.asarray(path.t[1:], dtype),
        true_pose=pose[1:],
        initial_pose=pose[0],
        landmarks=landmarks,
        compass_bias=bias,
        dvl_scale=scale,
        gyro_bias=gyro,
    )


def _random_walk(key, n: int, std0: ArrayLike, step: ArrayLike, dtype) -> Array:
    """``n`` values of a random walk: the first drawn with std ``std0``, then increments of
    std ``step``."""
    z = jax.random.normal(key, (n,), dtype)
    return std0 * z[0] + step * jnp.concatenate([jnp.zeros(1, dtype), jnp.cumsum(z[1:])])


def _fixes(key, position: Array, config: SimConfig):
    """Position fixes of every step (``None`` when ``config.fix_interval`` is 0): the true
    position plus white noise of ``fix_std`` per axis in every step whose interval holds a
    tick ``j * fix_interval`` (j >= 1, up to ``fix_until``); fix, fix_std, fix_count."""
    if config.fix_interval == 0:
        return None
    n = position.shape[0]
    k = jnp.arange(n)
    rate = 1.0 / config.fix_interval
    has = _ticks(k + 1, config.dt, rate) > _ticks(k, config.dt, rate)
    if config.fix_until is not None:
        has &= (k + 1) * config.dt <= config.fix_until + 1e-9 * config.dt
    dtype = position.dtype
    fix = position + config.fix_std * jax.random.normal(key, position.shape, dtype)
    return (
        jnp.where(has[:, None], fix, 0.0).astype(dtype),
        jnp.full(n, config.fix_std, dtype),
        has.astype(jnp.int32),
    )


# The noise levels of SimConfig: traced arguments of the compiled simulator (the other fields
# shape the program and are static), so that a sweep over sensor noise compiles once.
NOISE_FIELDS = (
    "p_detect",
    "clutter_rate",
    "sigma_range",
    "sigma_bearing_deg",
    "sigma_acc",
    "sigma_gyro",
    "sigma_compass_deg",
    "sigma_dvl",
    "compass_bias_deg",
    "compass_bias_walk_deg",
    "dvl_scale_std",
    "gyro_bias_deg_s",
    "gyro_bias_walk_deg_s",
    "fix_std",
)
_NOMINAL = SimConfig()


def _radians(degrees):
    """``math.radians`` of a float or a traced value (the same float64 product)."""
    return degrees * (math.pi / 180.0)


def split_noise_levels(config: SimConfig) -> tuple[SimConfig, dict]:
    """``config`` with its noise levels at the defaults (the static key of the compiled
    simulator), and the noise levels (its traced argument)."""
    if not isinstance(config, SimConfig):
        raise TypeError(f"config must be a jaxslam.sim.SimConfig, got {type(config).__name__}")
    levels = {name: float(getattr(config, name)) for name in NOISE_FIELDS}
    return dataclasses.replace(config, **{n: getattr(_NOMINAL, n) for n in NOISE_FIELDS}), levels


def with_noise_levels(static: SimConfig, levels: dict) -> SimConfig:
    """``static`` carrying the (traced) noise ``levels``; set past ``SimConfig``'s checks,
    which hold for the concrete values (checked when the caller's config was made)."""
    config = copy.copy(static)
    for name, value in levels.items():
        object.__setattr__(config, name, value)
    return config


@functools.partial(jax.jit, static_argnames=("scenario", "static"))
def _simulate_one(key, levels, scenario, static):
    return simulate(key, scenario, with_noise_levels(static, levels))


@functools.partial(jax.jit, static_argnames=("scenario", "static"))
def _simulate_many(keys, levels, scenario, static):
    return jax.vmap(lambda k: simulate(k, scenario, with_noise_levels(static, levels)))(keys)


def simulate_jit(key: ArrayLike, scenario: str, config: SimConfig = SimConfig()) -> SimMission:
    """:func:`simulate`, compiled once per scenario and per config up to its noise levels
    (:data:`NOISE_FIELDS`, traced: missions with other noise levels reuse the program)."""
    static, levels = split_noise_levels(config)
    return _simulate_one(key, levels, scenario, static)


def simulate_batch(keys: ArrayLike, scenario: str, config: SimConfig = SimConfig()) -> SimMission:
    """``B`` missions from ``B`` keys, stacked on a leading axis: the one-mission program of
    :func:`simulate_jit` run for each key (one compile for any ``B``, shared with
    :func:`simulate_jit`; a vmapped program took twice as long to compile and ran no faster,
    the steps being vectorized already). Traced keys (inside ``jit`` or ``vmap``) get one
    vmapped program instead."""
    static, levels = split_noise_levels(config)
    if isinstance(keys, jax.core.Tracer):
        return _simulate_many(keys, levels, scenario, static)
    missions = [_simulate_one(keys[i], levels, scenario, static) for i in range(len(keys))]
    return jax.tree.map(lambda *a: jnp.stack(a), *missions)


# ---------------------------------------------------------------------------------------------
# True loop events


class LoopTruth(NamedTuple):
    """The true loop events of a mission and which returns re-observe a landmark."""

    events: np.ndarray  # (E, 2) start, end time of each true loop event
    is_loop_return: np.ndarray  # (K,) bool per return


def loop_events(
    t: np.ndarray,
    position: np.ndarray,
    path_length: np.ndarray,
    landmark_id: np.ndarray,
    r_gt: float = 8.0,
    l_min: float = 120.0,
    gap: float = 20.0,
) -> LoopTruth:
    """True loop events from the returns of a mission.

    A return at time t (true vehicle position ``position``, path length ``path_length``) is a
    loop return when it re-observes landmark ``landmark_id`` that was also observed from a
    true position within ``r_gt`` of the current one, at least ``l_min`` of path length
    earlier. Loop returns closer than ``gap`` seconds to each other form one event.
    Inputs are per return (K,); clutter has id -1. Pure numpy; cost O(sum_j k_j^2) over the
    k_j returns of each landmark.
    """
    t = np.asarray(t, float)
    position = np.asarray(position, float).reshape(-1, 2)
    path_length = np.asarray(path_length, float)
    landmark_id = np.asarray(landmark_id)
    is_loop = np.zeros(t.shape[0], bool)
    for lm in np.unique(landmark_id[landmark_id >= 0]):
        idx = np.flatnonzero(landmark_id == lm)
        for chunk in np.array_split(idx, max(1, len(idx) // 512)):
            far_back = path_length[chunk, None] - path_length[None, idx] >= l_min
            near = (
                np.linalg.norm(position[chunk, None, :] - position[None, idx, :], axis=-1) <= r_gt
            )
            is_loop[chunk] = np.any(far_back & near, axis=1)
    times = np.sort(t[is_loop])
    if times.size == 0:
        return LoopTruth(np.zeros((0, 2)), is_loop)
    breaks = np.flatnonzero(np.diff(times) >= gap)
    starts = np.concatenate([[times[0]], times[breaks + 1]])
    ends = np.concatenate([times[breaks], [times[-1]]])
    return LoopTruth(np.stack([starts, ends], axis=1), is_loop)


def mission_loop_truth(mission: SimMission, config: SimConfig = SimConfig()) -> LoopTruth:
    """Loop truth of one (unbatched) simulated mission."""
    inputs = jax.tree.map(np.asarray, mission.inputs)
    pose = np.asarray(mission.true_pose)
    steps = np.linalg.norm(
        np.diff(np.concatenate([np.asarray(mission.initial_pose)[None, :2], pose[:, :2]]), axis=0),
        axis=1,
    )
    s = np.cumsum(steps)
    k, j = np.nonzero(inputs.sonar_valid)
    return loop_events(
        np.asarray(mission.t)[k],
        pose[k, :2],
        s[k],
        inputs.sonar_id[k, j],
        config.r_gt,
        config.l_min,
        config.loop_gap,
    )
