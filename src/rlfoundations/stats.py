"""Statistics for comparing runs across seeds, honestly, and for a sample of gradients.

Few seeds and skewed returns are the rule in RL, so every summary comes with its
uncertainty: a percentile bootstrap 95% confidence interval (scipy.stats.bootstrap), the
interquartile mean (IQM, the mean of the middle 50%, robust to one lucky or unlucky seed;
Agarwal et al. 2021), and two tests of a difference between two groups: Welch's t-test
(no equal-variance assumption) and the Mann-Whitney U test (no normality assumption).

:func:`gradient_stats` summarises K per-episode (or per-completion) policy gradients, as
``experiments.gradient_probe`` and the RLHF fine-tuner measure them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats


def iqm(x) -> float:
    """Interquartile mean: the mean of the values between the 25th and 75th percentiles."""
    return float(stats.trim_mean(np.asarray(x, dtype=float), 0.25))


def bootstrap_ci(x, statistic=np.mean, confidence: float = 0.95, n_resamples: int = 2000,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of ``statistic`` over the values ``x``."""
    x = np.asarray(x, dtype=float)
    if x.size < 2 or np.all(x == x[0]):
        v = float(statistic(x)) if x.size else float("nan")
        return v, v
    res = stats.bootstrap((x,), statistic, confidence_level=confidence, vectorized=False,
                          n_resamples=n_resamples, method="percentile",
                          random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


@dataclass
class Summary:
    n: int
    mean: float
    std: float
    median: float
    iqm: float
    ci_low: float
    ci_high: float

    def as_dict(self) -> dict:
        return asdict(self)


def summarize(x) -> Summary:
    """n, mean, sample std, median, IQM and the bootstrap 95% CI of the mean."""
    x = np.asarray(x, dtype=float)
    lo, hi = bootstrap_ci(x)
    return Summary(int(x.size), float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0,
                   float(np.median(x)), iqm(x), lo, hi)


def compare(a, b) -> dict:
    """Is group a different from group b? Welch's t, Mann-Whitney U, and the effect size.

    ``cohens_d`` uses the pooled standard deviation; ``prob_a_greater`` is the
    probability that a random value of a exceeds one of b (ties count half), the U
    statistic divided by n_a n_b.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    welch = stats.ttest_ind(a, b, equal_var=False)
    mw = stats.mannwhitneyu(a, b, alternative="two-sided")
    pooled = np.sqrt(((a.size - 1) * a.var(ddof=1) + (b.size - 1) * b.var(ddof=1))
                     / max(a.size + b.size - 2, 1))
    return {"mean_difference": float(a.mean() - b.mean()),
            "welch_t": float(welch.statistic), "welch_p": float(welch.pvalue),
            "mannwhitney_u": float(mw.statistic), "mannwhitney_p": float(mw.pvalue),
            "cohens_d": float((a.mean() - b.mean()) / pooled) if pooled > 0 else float("nan"),
            "prob_a_greater": float(mw.statistic / (a.size * b.size)),
            "levene_p": float(stats.levene(a, b).pvalue)}


def curve_band(curves: np.ndarray, confidence: float = 0.95, n_resamples: int = 1000,
               seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over runs of curves (runs, points) and a pointwise bootstrap CI of that mean.

    Vectorized: each resample is a row of counts W (how often each run is drawn), so all
    resampled means are one product W @ curves / runs.
    """
    curves = np.asarray(curves, dtype=float)
    runs = curves.shape[0]
    mean = curves.mean(0)
    if runs < 2:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(runs, np.full(runs, 1.0 / runs), size=n_resamples)
    means = counts @ curves / runs
    alpha = (1 - confidence) / 2
    return mean, np.quantile(means, alpha, axis=0), np.quantile(means, 1 - alpha, axis=0)


def gradient_stats(g: np.ndarray) -> dict[str, float]:
    """Over K gradients g (K, n_params), one per episode: the norm of their mean ||E g||,
    the total variance E||g - E g||^2 (the trace of their covariance), the relative variance
    E||g - E g||^2 / ||E g||^2 (scale-free: it compares estimators of different scales),
    and the mean cosine between each g_k and the mean of the other K - 1."""
    K = g.shape[0]
    mean = g.mean(0)
    total_var = float(((g - mean) ** 2).sum(1).mean())
    loo = (g.sum(0, keepdims=True) - g) / (K - 1)  # the mean of the other episodes
    cos = (g * loo).sum(1) / (np.linalg.norm(g, axis=1) * np.linalg.norm(loo, axis=1) + 1e-12)
    mean_sq = float(mean @ mean)
    return {"mean_norm": float(np.sqrt(mean_sq)), "total_variance": total_var,
            "relative_variance": total_var / mean_sq if mean_sq > 0 else float("inf"),
            "mean_cosine": float(cos.mean())}
