"""Chi-square quantiles and intervals: the one implementation the Monte-Carlo summary, the
run's consistency report and the noise fit share (host-side floats, not traced; the filter's
traced gates use :func:`jaxslam.association.chi2_2dof` and its kin)."""

from __future__ import annotations

import math


def chi2_ppf(p: float, dof: float) -> float:
    """Chi-square quantile by bisection on the regularized incomplete gamma function."""
    import jax

    lo, hi = 0.0, max(10.0, dof + 20 * math.sqrt(2 * dof) + 20)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(jax.scipy.special.gammainc(dof / 2.0, mid / 2.0)) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def chi2_interval(dof: float, prob: float = 0.95) -> tuple[float, float]:
    """The central interval holding ``prob`` of a chi-square(``dof``) variable."""
    return chi2_ppf((1 - prob) / 2, dof), chi2_ppf((1 + prob) / 2, dof)
