"""Exercise 2: REINFORCE with and without return normalization, over many seeds.

Both arms run the lesson's REINFORCE with the same seeds (so the same initial networks
and env seeds: a paired design). Per seed we take the mean return of the last ``last``
episodes (final performance) and of all episodes (the area under the learning curve).
Reported per arm: mean with a bootstrap 95% CI, IQM, median, the standard deviation across
seeds; between arms: Welch's t, Mann-Whitney U, the paired Wilcoxon signed-rank test on
the per-seed differences, Levene's test for equal variances, Cohen's d. The plot shows the
mean moving average of each arm with a bootstrap 95% band, and every seed faintly.

The gradient side of "high variance" is measured at the initial policy by
``gradient_probe`` (the relative variance of each estimator).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy import stats as sps

from rlfoundations import stats
from rlfoundations.experiments.sweep import make_jobs, run_jobs, status_of
from rlfoundations.runs import read_progress, write_json
from rlfoundations.settings import Count, NonNegativeInt, SeedCount, check

ARMS = {"normalized": True, "raw": False}


@dataclass
class VarianceSettings:
    """REINFORCE with and without return normalization across seeds (exercise 2)."""

    env: str = "CartPole-v1"
    """Gymnasium environment id."""
    seeds: SeedCount = 10
    """Seeds per arm (the same seeds in both arms)."""
    episodes: Count = 500
    """Training episodes per run."""
    last: Count = 100
    """Final performance: the mean return of the last this-many episodes."""
    window: Count = 50
    """Moving-average window of the plotted curves."""
    workers: Count = 2
    """Runs in parallel (processes, or Ray tasks)."""
    backend: Literal["local", "ray"] = "local"
    """Where the runs go: local processes, or a Ray cluster."""
    ray_address: str | None = None
    """Address of an existing Ray cluster (default: start a local one)."""
    probe_episodes: NonNegativeInt = 64
    """Episodes for the gradient-variance probe at the initial policy (0: skip it)."""
    out: str = "experiments/variance"
    """Output folder: runs, variance.json, curves.png."""

    def cross_check(self) -> None:
        if self.seeds < 2:
            raise ValueError(f"seeds must be >= 2 for any statistics, got {self.seeds}")
        if self.last > self.episodes:
            raise ValueError(f"last ({self.last}) cannot exceed episodes ({self.episodes})")
        if self.probe_episodes == 1:
            raise ValueError(f"probe_episodes must be 0 (skip the probe) or >= 2, "
                             f"got {self.probe_episodes}")


def run(s: VarianceSettings, progress: bool = True) -> dict:
    """Both arms' statistics; if a run failed, ``{"settings", "failed": [results]}`` instead
    (a rerun retries only those)."""
    check(s)
    out = Path(s.out)
    configs = [{"normalize_returns": v} for v in ARMS.values()]
    jobs = make_jobs("reinforce", configs, range(s.seeds), out / "runs",
                     common={"env": s.env, "episodes": s.episodes, "eval_every": 0,
                             "eval_episodes": 5})
    from rlfoundations.trainer import settings_for

    for job in jobs[:: s.seeds]:  # check before training: a budget the preset rounds up
        per = getattr(settings_for("reinforce", **job.settings), "episodes_per_update", 1)
        if s.episodes % per:
            raise ValueError(f"episodes ({s.episodes}) must be a multiple of "
                             f"episodes_per_update ({per}, from the preset for {s.env}): "
                             f"try --episodes {s.episodes + per - s.episodes % per}")
    results = run_jobs(jobs, out, s.workers, s.backend, progress, s.ray_address)
    failed = [r for r in results if status_of(r) not in ("ok", "diverged")]
    if failed or len(results) < len(jobs):
        return {"settings": vars(s), "failed": failed}
    curves, final, auc = {}, {}, {}
    for arm, flag in ARMS.items():
        rows = [[r["return"] for r in read_progress(j.run_dir, kind="episode")]
                for j in jobs if j.settings["normalize_returns"] == flag]
        if any(len(r) != s.episodes for r in rows):
            raise ValueError(f"{out / 'runs'}: a run has {min(map(len, rows))} episodes, "
                             f"not {s.episodes}")
        curves[arm] = np.array(rows)
        final[arm] = curves[arm][:, -s.last:].mean(1)
        auc[arm] = curves[arm].mean(1)
    result: dict[str, Any] = {"settings": vars(s), "arms": {}}
    for arm in ARMS:
        result["arms"][arm] = {"final": stats.summarize(final[arm]).as_dict(),
                               "auc": stats.summarize(auc[arm]).as_dict(),
                               "final_per_seed": final[arm].tolist()}
    diff = final["normalized"] - final["raw"]
    result["comparison_final"] = stats.compare(final["normalized"], final["raw"]) | {
        "wilcoxon_p": float(sps.wilcoxon(diff).pvalue) if np.any(diff != 0) else 1.0}
    result["comparison_auc"] = stats.compare(auc["normalized"], auc["raw"])
    if s.probe_episodes:
        from rlfoundations.experiments.gradient_probe import probe

        result["gradient_probe"] = probe(s.env, s.probe_episodes, seed=0)
    write_json(out / "variance.json", result)
    plot(curves, out / "curves.png", s.window, s.env)
    result["plot"] = str(out / "curves.png")
    return result


def plot(curves: dict[str, np.ndarray], path: Path, window: int, env: str) -> None:
    from rlfoundations.plots import moving_average, new_figure, save_figure

    fig, ax = new_figure(figsize=(10, 4.5))
    for (arm, runs), color in zip(curves.items(), ("C0", "C3"), strict=False):
        smooth = np.array([moving_average(r, window) for r in runs])
        for r in smooth:
            ax.plot(r, color=color, alpha=0.12, lw=0.8)
        mean, lo, hi = stats.curve_band(smooth)
        x = np.arange(len(mean))
        ax.fill_between(x, lo, hi, color=color, alpha=0.25)
        ax.plot(x, mean, color=color, lw=2, label=f"{arm} returns ({len(runs)} seeds)")
    ax.set_xlabel("Episode")
    ax.set_ylabel(f"Return ({window}-episode average)")
    ax.set_title(f"REINFORCE on {env}: with and without return normalization "
                 "(mean, bootstrap 95% CI, each seed)")
    ax.legend()
    save_figure(fig, path)
