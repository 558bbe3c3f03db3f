"""Tuning of loop-detector thresholds and noise covariances (built on ``jaxslam``; ``jaxslam``
never imports it).

- :mod:`tuning.problem`: B missions filtered once and reduced to threshold-independent
  detection tables plus their true loop events (:class:`~tuning.problem.LoopProblem`);
- :mod:`tuning.objectives`: F1, F-beta, recall at a minimum precision, hard and smooth;
- :mod:`tuning.space`: the box of thresholds searched and its unit-cube map;
- :mod:`tuning.search`: vectorized random / Latin-hypercube / grid search, gradient ascent on
  the smooth detector (optax), a cross-entropy population search; resumable
  (``tuning.search.search``; the module keeps its name, so it is not re-exported here);
- :mod:`tuning.noise`: maximum-likelihood noise standard deviations from logs (optimistix);
- :mod:`tuning.cli`: ``jaxslam tune`` and ``jaxslam fit-noise`` (entry point
  ``jaxslam.commands``).
"""

from tuning.objectives import OBJECTIVES, Objective
from tuning.problem import LoopProblem
from tuning.search import METHODS, Evaluator, SearchResult
from tuning.space import SearchSpace

__all__ = [
    "METHODS",
    "OBJECTIVES",
    "Evaluator",
    "LoopProblem",
    "Objective",
    "SearchResult",
    "SearchSpace",
]
