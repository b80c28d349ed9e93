"""Paired statistics over scenes for the sensitivity table: a seeded bootstrap interval of the mean
and a one-sided exact sign test (docs/evaluate.md, The verdict).

Why the sign test: the per-scene gains are small integers with many ties (0 is common after NMS),
and their distribution over scenes need not be symmetric. The sign test assumes neither (it only
asks whether a scene gains more often than it loses) and is exact for any number of scenes, where
the Wilcoxon signed-rank test assumes a symmetric distribution of the differences and loses its
exact null distribution under tied magnitudes. Ties (a gain of exactly 0) carry no sign and are
dropped, the usual rule (Dixon and Mood 1946). The price is power: with n scenes that all gain,
p = 0.5^n, so at least :data:`MIN_SCENES` scenes are needed before p can fall below 5 %.
"""

from __future__ import annotations

import math

import numpy as np

#: The significance level of the verdict (one-sided).
ALPHA = 0.05
#: Bootstrap resamples and seed of the interval (seeded: a report is reproducible byte for byte).
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
#: The interval's level.
LEVEL = 0.95


def scenes_needed(alpha: float = ALPHA) -> int:
    """The fewest non-tied scenes for which the one-sided sign test can reach ``alpha``: 0.5^n < alpha."""
    return math.floor(math.log(alpha) / math.log(0.5)) + 1 if alpha < 1 else 1


#: 5 at 5 %: 0.5^5 = 0.031 < 0.05 <= 0.5^4 = 0.0625.
MIN_SCENES = scenes_needed()


def sign_test_greater(values) -> tuple[float, int, int]:
    """One-sided exact sign test of "the gain is more often positive than negative".

    Returns:
        (p, n, k): p = P(Binomial(n, 1/2) >= k) with n the non-zero values and k the positive ones;
        p = 1 when n = 0 (no evidence either way).
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v) & (v != 0)]
    n, k = len(v), int(np.sum(v > 0))
    if n == 0:
        return 1.0, 0, 0
    p = sum(math.comb(n, j) for j in range(k, n + 1)) / 2.0**n
    return float(p), n, k


def bootstrap_mean_interval(values, level: float = LEVEL, resamples: int = BOOTSTRAP_RESAMPLES,
                            seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean over scenes (resampling scenes with replacement).

    (nan, nan) without values; (v, v) for a single value (an interval of no width, as the data
    allow no other). Seeded, so the same values give the same interval.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), size=(resamples, len(v)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)
