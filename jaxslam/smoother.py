"""A smoothed vehicle track for post-processing: each pose estimated from the whole log.

EKF-SLAM gives the causal track, each pose from the readings up to its own step. A log that
is processed after the mission can do better: :func:`smooth` runs a Rauch-Tung-Striebel pass
backwards over the filter's navigation chain (the pose and any bias states):
``G_k = P_k F_{k+1}' Pbar_{k+1}^-1``, ``xs_k = x_k + G_k (xs_{k+1} - xbar_{k+1})``,
``Ps_k = P_k + G_k (Ps_{k+1} - Pbar_{k+1}) G_k'`` (heading differences wrapped), with
``x_k, P_k`` the filter's estimate of the navigation block after step k and ``xbar, Pbar, F``
its prediction to step k + 1, recomputed exactly (:func:`causal_chain`; the prediction touches
the navigation block only). What the later steps learnt, a loop closure above all, so flows
back along the track.

One backward ``lax.scan`` over ``D = 5 + B`` entries per step: O(T D^3), nothing of the map's
size, a fraction of the filter's cost. On a navigation-only or linear-Gaussian model this is
the (extended) RTS smoother exactly. With landmarks it is an approximation: the exact smoother
of the full SLAM state also carries each pose's correlation with the map (what the map learnt
after step k about the pose at k), which needs the full covariance of every step. The
alternative that needs no such covariance, a localization pass against the final map before
the RTS pass (exact in the mean for a linear-Gaussian model, since E[pose | map, readings] is
affine in the map), was less accurate on simulated missions and on MRCLAM: the EKF's final map
is not the posterior mean a linear model would give (``docs/real-data.md``).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxslam import models, small_linalg
from jaxslam.contracts import FilterOptions, StepInputs
from jaxslam.ekf import (
    FilterParams,
    bias_noise,
    process_noise,
)


class ForwardPass(NamedTuple):
    """Per step of a forward (filter) pass: the filtered navigation block, and its prediction
    from the step before with the motion Jacobian used (step 0's are not read)."""

    mean: Float[Array, "T D"]
    cov: Float[Array, "T D D"]
    predicted_mean: Float[Array, "T D"]
    predicted_cov: Float[Array, "T D D"]
    jacobian: Float[Array, "T D D"]


class Smoothed(NamedTuple):
    """The smoothed navigation block of every step (pose first, then any bias states)."""

    mean: Float[Array, "T D"]
    cov: Float[Array, "T D D"]


def _motion_jacobian(nav, control, dt, model):
    if model.n_bias:
        return models.nav_motion_jacobian(nav, control, dt, model)
    return models.motion_jacobian(nav, control, dt)


def rts(forward: ForwardPass, heading: int | None = 2) -> Smoothed:
    """The Rauch-Tung-Striebel backward pass over a forward pass's navigation chain (module
    docstring, step 2); the last step's smoothed estimate is its filtered one. ``heading``:
    the index of the angle whose differences are wrapped (None: none, a linear state). A
    direction of exactly zero predicted variance (a state held fixed) gets a zero gain."""

    def body(carry, xs):
        xs_next, ps_next = carry
        x, p, x_bar, p_bar, f = xs
        # exactly-zero directions (e.g. a zero initial std with no process noise): unit
        # diagonal, so the factorisation exists and their gain columns are P F' e_i = 0
        p_bar_safe = p_bar + jnp.diag((jnp.diag(p_bar) == 0).astype(p_bar.dtype))
        chol = small_linalg.cholesky(0.5 * (p_bar_safe + p_bar_safe.T))
        gain = small_linalg.cho_solve(chol, f @ p).T  # P F' Pbar^-1 (Pbar, P symmetric)
        diff = xs_next - x_bar
        if heading is not None:
            diff = diff.at[heading].set(models.wrap_angle(diff[heading]))
        x_s = x + gain @ diff
        if heading is not None:
            x_s = x_s.at[heading].set(models.wrap_angle(x_s[heading]))
        p_s = p + gain @ (ps_next - p_bar) @ gain.T
        p_s = 0.5 * (p_s + p_s.T)
        return (x_s, p_s), (x_s, p_s)

    last = (forward.mean[-1], forward.cov[-1])
    xs = (
        forward.mean[:-1],
        forward.cov[:-1],
        forward.predicted_mean[1:],
        forward.predicted_cov[1:],
        forward.jacobian[1:],
    )
    _, (mean, cov) = jax.lax.scan(body, last, xs, reverse=True)
    return Smoothed(jnp.concatenate([mean, last[0][None]]), jnp.concatenate([cov, last[1][None]]))


def nav_track(outputs) -> tuple[Array, Array]:
    """The navigation block's mean ``(T, D)`` and covariance ``(T, D, D)`` per step from
    :class:`jaxslam.contracts.StepOutputs` (pose, bias states and their covariances)."""
    mean = jnp.concatenate([outputs.pose, outputs.bias], axis=-1)
    top = jnp.concatenate([outputs.pose_cov, outputs.pose_bias_cov], axis=-1)
    bottom = jnp.concatenate(
        [jnp.swapaxes(outputs.pose_bias_cov, -1, -2), outputs.bias_cov], axis=-1
    )
    return mean, jnp.concatenate([top, bottom], axis=-2)


@partial(jax.jit, static_argnames=("options",))
def smooth(
    params: FilterParams,
    inputs: StepInputs,
    outputs,
    options: FilterOptions,
) -> Smoothed:
    """The smoothed navigation block of one log: ``inputs`` the gridded steps the filter ran
    (time axis first), ``outputs`` its :class:`jaxslam.contracts.StepOutputs`, ``options`` its
    static options (the bias states of ``options.model``). Map over logs with ``jax.vmap``."""
    mean, cov = nav_track(outputs)
    return rts(causal_chain(params, inputs, mean, cov, options))


def causal_chain(
    params: FilterParams,
    inputs: StepInputs,
    mean: Float[Array, "T D"],
    cov: Float[Array, "T D D"],
    options: FilterOptions,
) -> ForwardPass:
    """The causal filter's own navigation chain as a forward pass: its filtered navigation
    block per step, each step's prediction recomputed from the step before (the filter's
    prediction of the navigation block, exactly: it touches nothing else)."""
    noise, model = params.noise, options.model

    def one(x, p, inp):
        jac = _motion_jacobian(x, inp.control, inp.dt, model)
        if model.n_bias:
            x_bar = models.nav_motion(x, inp.control, inp.dt, model)
            walk = bias_noise(noise, model, x.dtype)[1]
        else:
            x_bar = models.motion(x, inp.control, inp.dt)
            walk = None
        q = process_noise(noise, inp.control, inp.dt, walk)
        x_bar = x_bar.at[2].set(models.wrap_angle(x_bar[2]))
        return x_bar, jac @ p @ jac.T + q, jac

    nxt = jax.tree.map(lambda a: a[1:], inputs)
    x_bar, p_bar, jac = jax.vmap(one)(mean[:-1], cov[:-1], nxt)

    def pad(a):  # step 0 has no step before it: its own values (unused by rts)
        return jnp.concatenate([a[:1], a])

    return ForwardPass(mean, cov, pad(x_bar), pad(p_bar), pad(jac))
