"""jaxslam: jit-compiled, differentiable EKF-SLAM with loop-closure detection for AUVs.

The public API (see README.md):

- models: :mod:`jaxslam.models` (eqs. 2-4 of the paper and the inverse sonar model)
- filter: :func:`init_belief`, :func:`predict`, :func:`update_nav`, :func:`step`,
  :func:`run_filter`, pytrees :class:`Belief`, :class:`StepInputs`, :class:`StepOutputs`,
  :class:`FilterParams`, :class:`NoiseParams`, status bits :class:`RESULTS`
- association: :mod:`jaxslam.association` (gating, NN, ICNN, JCBB)
- loop closure: :mod:`jaxslam.loop_closure` (the five rules, hard and smooth, event scoring);
  :func:`gated_step` runs the filter with the detector in gate mode
- simulation: :mod:`jaxslam.sim`; logs: :mod:`jaxslam.io`, :mod:`jaxslam.grid`
- evaluation: :mod:`jaxslam.metrics`

Importing jaxslam never changes JAX's global configuration: enable float64 yourself with
``jax.config.update("jax_enable_x64", True)`` when you want it.
"""

from jaxslam import association, grid, io, loop_closure, metrics, models, sim
from jaxslam.filter import (
    RESULTS,
    Belief,
    Counters,
    FilterParams,
    NoiseParams,
    StepInputs,
    StepOutputs,
    default_noise,
    default_params,
    gated_step,
    init_belief,
    no_sonar,
    predict,
    run_filter,
    step,
    update_nav,
    update_sonar,
)

__all__ = [
    "RESULTS",
    "Belief",
    "Counters",
    "FilterParams",
    "NoiseParams",
    "StepInputs",
    "StepOutputs",
    "association",
    "default_noise",
    "default_params",
    "gated_step",
    "grid",
    "init_belief",
    "io",
    "loop_closure",
    "metrics",
    "models",
    "no_sonar",
    "predict",
    "run_filter",
    "sim",
    "step",
    "update_nav",
    "update_sonar",
]
__version__ = "0.1.0"
