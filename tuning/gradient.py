"""The smooth detector's objective differentiated with respect to the noise sigmas, through the
filter.

Associations switch discretely, so they are held fixed within a step of a search (the
"labels held fixed" estimate, as the noise fit does): one pass with the configured method
(ICNN, say) labels every sonar return with the landmark it was fused with or started
(:func:`tuning.noise.labels_from`), and the differentiated filter replays those labels with
``known`` association. Replaying them gives the same track as the pass that made them (a
landmark seen once, or a tentative one removed later, changes no pose), and it is a smooth
function of the sigmas: its gradient agrees with finite differences, which the test checks.
The gradient is reverse mode through ``jax.checkpoint`` segments of the filter, keeping only
what the detector reads of each step (:class:`KeepDetectorInputs`), then through the
detection table and the smooth detector (:func:`jaxslam.loop_closure.smooth_table`).

``theta`` is the log of a factor on each named sigma of the base config (0: the base), so a
vector sigma keeps its ratios and ``d objective / d theta`` is the derivative in the log of
the sigma.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam import loop_closure as lc
from jaxslam.config import Config
from jaxslam.contracts import FilterOptions
from jaxslam.ekf import FilterParams, Observe, init_belief, run_filter
from tuning import noise as noise_mod
from tuning import space as space_mod
from tuning.objectives import Objective
from tuning.problem import pad_events

CHUNK = noise_mod.CHUNK  # steps per checkpointed segment of the reverse pass


@dataclasses.dataclass(frozen=True)
class KeepDetectorInputs(Observe):
    """Each step's :class:`jaxslam.loop_closure.DetectorInputs` only (what the detection table
    is built from)."""

    def hook(self, acc, prior, inputs, belief, out, extra):
        """Keep what the detector reads of the step."""
        return acc, lc.inputs_from_outputs(out)


KEEP_DETECTOR = KeepDetectorInputs()


class Labelled(NamedTuple):
    """Missions with their returns labelled by one pass (a leading mission axis)."""

    inputs: object  # StepInputs: returns labelled (sonar_id), unlabelled ones left out
    pose0: np.ndarray  # (B, 5)
    std0: np.ndarray  # (B, 5)
    events: np.ndarray  # (B, E, 2)
    event_valid: np.ndarray  # (B, E)
    tol: float
    slots: int  # landmark slots the replay needs
    capacity: int  # detection-table capacity


class Statics(NamedTuple):
    """The static settings of the differentiated program (hashable)."""

    names: tuple[str, ...]  # the sigmas of theta, FilterSpace names
    options: FilterOptions  # known association
    slots: int
    capacity: int
    anchor: str
    buffer: int
    objective: Objective


def label(missions, labels: np.ndarray, cfg: Config) -> Labelled:
    """The returns of ``missions`` (:class:`tuning.joint.Missions`) labelled by ``labels``
    ((B, T, M), :func:`tuning.noise.labels_from` of their pass with the config's
    association)."""
    labels = noise_mod.canonical(np.asarray(labels))
    inp = missions.inputs
    valid = np.asarray(inp.sonar_valid) & (labels >= 0)
    inputs = inp._replace(sonar_valid=valid, sonar_id=np.where(valid, labels, -1))
    placed = np.any(valid, axis=-1)  # the replay places exactly the labelled returns
    ev, ev_valid = pad_events(missions.events)
    return Labelled(
        jax.tree.map(jnp.asarray, inputs),
        np.asarray(missions.pose0),
        np.asarray(missions.std0),
        ev,
        ev_valid,
        float(cfg.detector.tol),
        noise_mod.labelled_slots(labels),
        max(1, int(np.max(np.sum(placed, axis=-1)))),
    )


def statics(names, cfg: Config, labelled: Labelled, objective: Objective) -> Statics:
    """The static settings for ``names`` (sigmas of :data:`tuning.space.NOISE_FIELDS` or
    :data:`tuning.space.BIAS_FIELDS`)."""
    bad = [n for n in names if space_mod._kind(n) != "log"]
    if bad:
        raise ValueError(f"only noise sigmas are differentiated, not {bad}")
    return Statics(
        tuple(names),
        cfg.options(association="known"),
        labelled.slots,
        labelled.capacity,
        cfg.detector.anchor,
        int(cfg.detector.buffer),
        objective,
    )


def _params(theta, base: FilterParams, names) -> FilterParams:
    fields = {}
    for i, name in enumerate(names):
        field = space_mod.NOISE_FIELDS.get(name, name)
        fields[field] = getattr(base.noise, field) * jnp.exp(theta[i])
    zero = jnp.zeros((), theta.dtype)
    # the replay keeps every labelled landmark and every compass/DVL reading
    return base._replace(
        noise=base.noise._replace(**fields),
        tentative_window=zero,
        nav_gate_prob=jnp.ones((), theta.dtype),
    )


def smooth_objective(theta, base, detector, labelled: Labelled, temperature, st: Statics):
    """The smooth detector's objective, pooled over the missions, of the filter with the
    sigmas ``base * exp(theta)`` replaying the labels (differentiable in ``theta``)."""
    p = _params(theta, base, st.names)
    dtype = theta.dtype

    def one(inp, pose0, std0, ev, ev_valid):
        b0 = init_belief(
            pose0.astype(dtype),
            std0.astype(dtype),
            st.slots,
            dtype=dtype,
            model=st.options.model,
            noise=p.noise,
        )
        _, di = run_filter(p, b0, inp, st.options, observe=KEEP_DETECTOR, checkpoint=CHUNK)
        table = lc.build_table(
            di,
            capacity=st.capacity,
            n_max=st.slots,
            anchor=st.anchor,
            buffer=st.buffer,
            anchor_spacing=detector.anchor_spacing,
        )
        intensity = lc.smooth_table(detector, table, temperature)
        return jnp.stack(lc.smooth_counts(intensity, table.t, ev, ev_valid, labelled.tol))

    per_mission = (
        labelled.inputs,
        jnp.asarray(labelled.pose0),
        jnp.asarray(labelled.std0),
        jnp.asarray(labelled.events),
        jnp.asarray(labelled.event_valid),
    )
    # one mission after another (lax.map): the reverse pass holds one mission's segments
    counts = jnp.sum(jax.lax.map(lambda a: one(*a), per_mission), axis=0)
    return st.objective.soft(counts[0], counts[1], counts[2])


@partial(jax.jit, static_argnames=("st",))
def value_and_grad(theta, base, detector, labelled_arrays, temperature, st: Statics):
    """:func:`smooth_objective` and its gradient in ``theta`` (reverse mode)."""
    labelled = Labelled(*labelled_arrays[:5], labelled_arrays[5], st.slots, st.capacity)
    return jax.value_and_grad(smooth_objective)(theta, base, detector, labelled, temperature, st)


def arrays(labelled: Labelled):
    """The traced part of ``labelled`` for :func:`value_and_grad`."""
    return (*labelled[:5], jnp.asarray(labelled.tol))
