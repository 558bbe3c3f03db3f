"""jaxslam: jit-compiled, differentiable EKF-SLAM with loop-closure detection for AUVs.

The public API (see README.md):

- models: :mod:`jaxslam.models` (eqs. 2-4 of the paper and the inverse sonar model)
- filter: :func:`init_belief`, :func:`predict`, :func:`update_nav`, :func:`update_fix`,
  :func:`step`, :func:`run_filter`, pytrees :class:`Belief`, :class:`StepInputs`,
  :class:`StepOutputs`, :class:`FilterParams`, :class:`NoiseParams`, the static settings
  :class:`FilterOptions` (its bias states: :class:`NavModel`), status bits :class:`RESULTS`
- association: :mod:`jaxslam.association` (gating, NN, ICNN, JCBB)
- loop closure: :mod:`jaxslam.loop_closure` (the five rules, hard and smooth, event scoring);
  :func:`gated_step` runs the filter with the detector in gate mode
- simulation: :mod:`jaxslam.sim`; logs: :mod:`jaxslam.logs`, :mod:`jaxslam.grid`
- evaluation: :mod:`jaxslam.metrics`

Importing jaxslam never changes JAX's global configuration: enable float64 yourself with
``jax.config.update("jax_enable_x64", True)`` when you want it.
"""

import importlib as _importlib

# Everything below is imported on first use (PEP 562), so that ``python -m jaxslam`` and the
# ``jaxslam`` command can handle Ctrl-C before JAX is imported: ``jaxslam.run_filter`` and
# ``from jaxslam import run_filter`` work as if these lines were plain imports.
_SUBMODULES = ("association", "grid", "logs", "loop_closure", "metrics", "models", "sim")
_FROM_FILTER = (
    "RESULTS",
    "Belief",
    "Counters",
    "FilterOptions",
    "FilterParams",
    "NavModel",
    "NoiseParams",
    "StepInputs",
    "StepOutputs",
    "default_noise",
    "default_params",
    "gated_step",
    "init_belief",
    "no_sonar",
    "predict",
    "run_filter",
    "step",
    "update_fix",
    "update_nav",
    "update_sonar",
)


def __getattr__(name: str):
    if name in _FROM_FILTER:
        value = getattr(_importlib.import_module("jaxslam.ekf"), name)
    elif not name.startswith("__"):
        try:
            value = _importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


__all__ = [*_FROM_FILTER, *_SUBMODULES]
__version__ = "0.1.0"
