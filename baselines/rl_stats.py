"""Statistics over training seeds, the rliable convention: interquartile mean and 95% bootstrap intervals.

rliable 1.2.0 itself is not used: it installs with the project's pins but fails on import (it requires
``arch < 8``, and arch 7.2.0 breaks on pandas 3.1's ``deprecate_kwarg``), and pinning pandas 2 for it would
pull an older stack under everything else. So the same two statistics are computed here with numpy/scipy:

* IQM (Agarwal et al. 2021): the mean of the middle 50% of the values, ``scipy.stats.trim_mean(x, 0.25)``
  (with fewer than 4 values this trims nothing below a whole value: 5 seeds give the mean of the middle 3
  after scipy's rounding);
* its 95% interval: the percentile bootstrap over seeds (``scipy.stats.bootstrap``, 2000 resamples, a seeded
  Generator), as rliable's ``get_interval_estimates`` does per task.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

__all__ = ["iqm", "iqm_interval"]


def iqm(values) -> float:
    """Interquartile mean of a 1-D sequence (NaN for an empty one)."""
    x = np.asarray(values, float).ravel()
    return float(stats.trim_mean(x, 0.25)) if x.size else float("nan")


def iqm_interval(values, *, confidence: float = 0.95, resamples: int = 2000, seed: int = 0
                 ) -> tuple[float, float, float]:
    """(IQM, low, high): the IQM over seeds and its percentile-bootstrap interval.

    With one value the interval is that value; with identical values, a zero-width interval.
    """
    x = np.asarray(values, float).ravel()
    point = iqm(x)
    if x.size < 2 or np.all(x == x[0]):
        return point, point, point
    res = stats.bootstrap((x,), lambda s, axis=-1: stats.trim_mean(s, 0.25, axis=axis), n_resamples=resamples,
                          confidence_level=confidence, method="percentile", rng=np.random.default_rng(seed))
    return point, float(res.confidence_interval.low), float(res.confidence_interval.high)
