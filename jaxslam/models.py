"""The paper's AUV models: motion (eq. 2), sonar (eq. 3), compass + DVL (eq. 4), and their
augmentation by bias states (:class:`jaxslam.contracts.NavModel`).

Pure functions of single (unbatched) arrays; vmap them for batches. Jacobians come from
``jax.jacfwd`` (see :func:`motion_jacobian`, :func:`nav_motion_jacobian`,
:func:`nav_measurement_jacobian`, :func:`sonar_jacobians`, :func:`inverse_sonar_jacobians`).

Conventions: pose ``[x, y, phi, vx, vy]`` with ``(vx, vy)`` in the body frame and ``phi``
counter-clockwise from the world x axis; controls ``[ax, ay, w]`` (body accelerations and yaw
rate from the IMU); sonar ``[range, bearing]`` with bearing relative to the heading,
counter-clockwise positive. The navigation block ``nav`` is the pose followed by the bias
states a :class:`~jaxslam.contracts.NavModel` enables, in the order of
:data:`~jaxslam.contracts.BIAS_STATES` (``model.nav_dim`` entries); with every bias off it is
the pose and the functions below are the paper's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from jaxslam.contracts import NavModel

POSE_DIM = 5
LANDMARK_DIM = 2
SONAR_DIM = 2
NAV_DIM = 3


def wrap_angle(a: ArrayLike) -> Array:
    """Wrap angles to [-pi, pi)."""
    w = (a + jnp.pi) % (2 * jnp.pi) - jnp.pi
    # (a + pi) just below 0 rounds to 2 pi in the modulo, which would give +pi.
    return jnp.where(w >= jnp.pi, w - 2 * jnp.pi, w)


def safe_norm(d: Float[ArrayLike, "... 2"]) -> Float[Array, " ..."]:
    """Euclidean norm whose gradient stays finite at zero (double-where guard)."""
    sq = jnp.sum(d * d, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def safe_arctan2(y: ArrayLike, x: ArrayLike) -> Array:
    """arctan2 whose gradient stays finite at the origin."""
    origin = (x == 0) & (y == 0)
    return jnp.where(origin, 0.0, jnp.arctan2(jnp.where(origin, 0.0, y), jnp.where(origin, 1.0, x)))


def motion(
    pose: Float[ArrayLike, " 5"], control: Float[ArrayLike, " 3"], dt: Float[ArrayLike, ""]
) -> Array:
    """Eq. (2) without its noise terms: the pose after ``dt`` seconds under ``control``."""
    x, y, phi, vx, vy = pose
    ax, ay, w = control
    sx = vx * dt + 0.5 * ax * dt * dt
    sy = vy * dt + 0.5 * ay * dt * dt
    c, s = jnp.cos(phi), jnp.sin(phi)
    return jnp.stack(
        [x + sx * c - sy * s, y + sx * s + sy * c, phi + w * dt, vx + ax * dt, vy + ay * dt]
    )


def motion_jacobian(pose: ArrayLike, control: ArrayLike, dt: ArrayLike) -> Float[Array, " ..."]:
    """d motion / d pose."""
    return jax.jacfwd(motion)(pose, control, dt)


def nav_motion(
    nav: Float[ArrayLike, " D"],
    control: Float[ArrayLike, " 3"],
    dt: Float[ArrayLike, ""],
    model: NavModel,
) -> Float[Array, " D"]:
    """Eq. (2) on the navigation block: the pose moves with the IMU's yaw rate corrected by the
    gyro bias, ``w - b_w`` (when ``model.gyro_bias``); the bias states are random walks, so
    their mean stays (``model`` is static)."""
    nav = jnp.asarray(nav)
    control = jnp.asarray(control)
    if model.gyro_bias:
        control = control.at[2].add(-nav[model.index("gyro_bias")])
    if not _dvl_frame(model):
        return jnp.concatenate([motion(nav[:POSE_DIM], control, dt), nav[POSE_DIM:]])
    # the velocity slots hold u = (1 + s) R(m) v, the velocity the DVL sees: the body
    # velocity the position integrates is R(m)^T u / (1 + s), and u moves by a dt
    gain, rot = _dvl_gain_rotation(nav, model)
    body = rot.T @ nav[3:POSE_DIM] / gain
    moved = motion(jnp.concatenate([nav[:3], body]), control, dt)
    u = nav[3:POSE_DIM] + control[:2] * dt
    return jnp.concatenate([moved[:3], u, nav[POSE_DIM:]])


def _dvl_frame(model: NavModel) -> bool:
    """Whether the velocity slots hold the DVL-frame velocity (a DVL scale or misalignment
    state is on)."""
    return model.dvl_scale or model.dvl_misalignment


def _dvl_gain_rotation(nav: Array, model: NavModel) -> tuple[Array, Array]:
    """(1 + s, R(m)) of the DVL model (1 and the identity for the states that are off)."""
    one = jnp.ones((), nav.dtype)
    gain = one + nav[model.index("dvl_scale")] if model.dvl_scale else one
    if model.dvl_misalignment:
        m = nav[model.index("dvl_misalignment")]
        c, s = jnp.cos(m), jnp.sin(m)
        rot = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    else:
        rot = jnp.eye(2, dtype=nav.dtype)
    return gain, rot


def nav_motion_jacobian(
    nav: ArrayLike, control: ArrayLike, dt: ArrayLike, model: NavModel
) -> Float[Array, "D D"]:
    """d nav_motion / d nav (``model`` static)."""
    return jax.jacfwd(nav_motion)(nav, control, dt, model)


def process_noise_cov(
    q_xy: Float[ArrayLike, " 2"],
    q_phi: Float[ArrayLike, ""],
    q_v: Float[ArrayLike, " 2"],
    dt: ArrayLike,
    walk: Float[ArrayLike, " B"] | None = None,
    q_turn: Float[ArrayLike, ""] | None = None,
    yaw_rate: Float[ArrayLike, ""] | None = None,
) -> Float[Array, " ..."]:
    """Q = blockdiag(Q^N, Q^L) for one step of ``dt`` seconds, followed by the bias states'
    random-walk densities ``walk`` (one per bias state, 0 for a constant one) when given.

    The sigmas are densities per sqrt(second), so the per-step covariance of eq. (2) is
    ``sigma**2 * dt`` and a setting means the same thing on any time grid.

    ``q_turn`` [rad / sqrt(rad)] adds heading noise that grows with the angle turned (wheel
    slip in turns, Thrun's odometry alpha_1): the heading's variance grows by
    ``q_turn**2 * |yaw_rate| * dt`` on top of ``q_phi**2 * dt``, ``yaw_rate`` the measured one
    (the control, not the estimate). 0 (or None) adds nothing, exactly.
    """
    dtype = jnp.result_type(q_phi)
    heading = jnp.asarray(q_phi) ** 2
    if q_turn is not None:
        q_turn = jnp.asarray(q_turn, dtype)
        turned = jnp.abs(jnp.asarray(0.0 if yaw_rate is None else yaw_rate, dtype))
        # where: a non-finite rate with q_turn = 0 must not make the variance NaN
        heading = heading + jnp.where(q_turn > 0, q_turn * q_turn * turned, 0.0)
    parts = [jnp.asarray(q_xy) ** 2, heading[None], jnp.asarray(q_v) ** 2]
    if walk is not None:
        parts.append(jnp.asarray(walk, dtype).reshape(-1) ** 2)
    return jnp.diag(jnp.concatenate(parts) * dt)


def sonar(pose: Float[ArrayLike, " 3"], landmark: Float[ArrayLike, " 2"]) -> Float[Array, " 2"]:
    """Eq. (3): range and bearing (wrapped) from pose ``[x, y, phi]`` to a point landmark."""
    d = landmark - pose[:2]
    bearing = safe_arctan2(d[1], d[0]) - pose[2]
    return jnp.stack([safe_norm(d), wrap_angle(bearing)])


def sonar_jacobians(
    pose: Float[ArrayLike, " 3"], landmark: Float[ArrayLike, " 2"]
) -> tuple[Float[Array, "2 3"], Float[Array, "2 2"]]:
    """(d sonar / d [x, y, phi], d sonar / d landmark)."""
    return jax.jacfwd(sonar, argnums=(0, 1))(pose, landmark)


def inverse_sonar(pose: Float[ArrayLike, " 3"], z: Float[ArrayLike, " 2"]) -> Float[Array, " 2"]:
    """The landmark position that would produce return ``z = [range, bearing]`` from ``pose``."""
    r, b = z
    a = pose[2] + b
    return jnp.stack([pose[0] + r * jnp.cos(a), pose[1] + r * jnp.sin(a)])


def inverse_sonar_jacobians(
    pose: Float[ArrayLike, " 3"], z: Float[ArrayLike, " 2"]
) -> tuple[Float[Array, "2 3"], Float[Array, "2 2"]]:
    """(d inverse_sonar / d [x, y, phi], d inverse_sonar / d [range, bearing])."""
    return jax.jacfwd(inverse_sonar, argnums=(0, 1))(pose, z)


def nav(pose: Float[ArrayLike, " 5"]) -> Float[Array, " 3"]:
    """Eq. (4): compass heading and DVL body velocities ``[phi, vx, vy]``."""
    return pose[2:5]


def nav_measurement(nav: Float[ArrayLike, " D"], model: NavModel) -> Float[Array, " 3"]:
    """Eq. (4) with the bias states of ``model`` (static): the compass reads ``phi + b_c``,
    the DVL ``(1 + s) R(m) [vx, vy]`` (``R(m)`` the rotation by the misalignment ``m``); with
    every bias off it is :func:`nav`."""
    nav = jnp.asarray(nav)
    heading = nav[2]
    if model.compass_bias:
        heading = heading + nav[model.index("compass_bias")]
    if model.n_bias == 0:
        return nav[2:5]
    # with a DVL scale or misalignment state the velocity slots already hold (1 + s) R(m) v
    # (see nav_motion), so the DVL reading is linear in the state
    return jnp.concatenate([heading[None], nav[3:5]])


def nav_measurement_jacobian(nav: ArrayLike, model: NavModel) -> Float[Array, "3 D"]:
    """d nav_measurement / d nav (``model`` static)."""
    return jax.jacfwd(nav_measurement)(nav, model)


def nav_residual(
    z: Float[ArrayLike, " 3"], predicted: Float[ArrayLike, " 3"]
) -> Float[Array, " 3"]:
    """Innovation of eq. (4) with the heading part wrapped to [-pi, pi)."""
    r = z - predicted
    return r.at[0].set(wrap_angle(r[0]))


def sonar_residual(z: Float[ArrayLike, "... 2"], predicted: Float[ArrayLike, "... 2"]) -> Array:
    """Innovation of eq. (3) with the bearing part wrapped to [-pi, pi)."""
    r = z - predicted
    return r.at[..., 1].set(wrap_angle(r[..., 1]))
