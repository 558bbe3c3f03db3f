"""Tuning of loop-detector thresholds and noise covariances (built on ``jaxslam``).

This package depends on ``jaxslam`` and never the reverse. The searchers and the noise fitter
arrive with the tuner issue; the filter already exposes what they need: traced noise sigmas
and gate probabilities (:class:`jaxslam.FilterParams`) and the per-step innovation
log-likelihood (``StepOutputs.loglik``), differentiable with ``jax.grad``.
"""
