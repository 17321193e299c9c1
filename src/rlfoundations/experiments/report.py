"""Reporting many runs as rliable recommends (Agarwal et al. 2021, "Deep RL at the Edge of
the Statistical Precipice"): aggregate metrics of normalized scores with stratified
bootstrap confidence intervals, the probability of improvement, and performance profiles.

A run's score is the mean of its last ``last`` deterministic evaluations (progress.csv),
normalized per env by stated references (``presets/reference_scores.json``: the mean return
of random actions, and the RL Zoo's published PPO score):

    x_norm = (x - x_random) / (x_reference - x_random)

so 0 is random and 1 is the Zoo's. Over a group's scores x_{n,m} (run n of task m, M tasks):

    IQM              the mean of the middle 50% of all the N x M scores (scipy's trim_mean,
                     25% cut at each end)
    median, mean     of the per-task mean scores
    optimality gap   gamma - mean_{n,m} min(x_{n,m}, gamma), gamma = 1: how far below the
                     reference, a score above it counting as no better than it
    P(X > Y)         1/M sum_m P(X_m > Y_m) + 1/2 P(X_m = Y_m), each the Mann-Whitney U
                     statistic over n_x n_y
    profile(tau)     the fraction of runs whose score exceeds tau (over each task's runs,
                     averaged over the tasks)

The intervals are percentile bootstraps, stratified: each resample draws, within every task
separately, as many runs as that task has, with replacement (runs are the random unit, the
tasks fixed); two groups compared are resampled independently.

Why our own numpy and not the rliable package: rliable 1.2 pulls in arch, statsmodels,
pandas and seaborn for what is a few array operations here, and does not import under
pandas 3; it also needs the same number of runs in every task (ours takes any). The numbers
are the same: tests/test_report.py checks every point estimate against rliable's, and the
intervals to within the bootstrap's own noise, where rliable is installed. The resamples are
vectorized (one index array for all of them), and seeded: a report is reproducible.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from scipy import stats

Tasks = list[np.ndarray]  # one 1-D array of run scores per task (env)
Statistic = Callable[[Tasks], np.ndarray]  # resampled tasks (reps, n_m) -> (reps,)


# ------------------------------------------------------------------ metrics
def _flat(tasks: Tasks) -> np.ndarray:
    """(reps, sum_m n_m): every run of every task, side by side."""
    return np.concatenate([np.atleast_2d(t) for t in tasks], axis=-1)


def iqm(tasks: Tasks) -> np.ndarray:
    """Interquartile mean of all runs of all tasks: trim_mean(x, 0.25)."""
    return np.asarray(stats.trim_mean(_flat(tasks), 0.25, axis=-1))


def median(tasks: Tasks) -> np.ndarray:
    """Median over tasks of the per-task mean scores."""
    return np.median(np.stack([np.atleast_2d(t).mean(-1) for t in tasks], -1), axis=-1)


def mean(tasks: Tasks) -> np.ndarray:
    """Mean over tasks of the per-task mean scores."""
    return np.stack([np.atleast_2d(t).mean(-1) for t in tasks], -1).mean(-1)


def optimality_gap(tasks: Tasks, gamma: float = 1.0) -> np.ndarray:
    """gamma - mean_{n,m} min(x_{n,m}, gamma)."""
    return gamma - np.minimum(_flat(tasks), gamma).mean(-1)


METRICS: dict[str, Statistic] = {"iqm": iqm, "median": median, "mean": mean,
                                 "optimality_gap": optimality_gap}


def probability_of_improvement(x: Tasks, y: Tasks) -> np.ndarray:
    """P(X > Y) = 1/M sum_m [P(X_m > Y_m) + 1/2 P(X_m = Y_m)] (rliable's, from the
    Mann-Whitney U statistic), for resampled tasks too ((reps, n) arrays)."""
    per_task = []
    for xm, ym in zip(x, y, strict=True):
        xm, ym = np.atleast_2d(xm)[..., :, None], np.atleast_2d(ym)[..., None, :]
        per_task.append(((xm > ym) + 0.5 * (xm == ym)).mean((-2, -1)))
    return np.mean(per_task, axis=0)


def profile(tasks: Tasks, taus: np.ndarray) -> np.ndarray:
    """Performance profile: the fraction of runs with a score above each tau, per task,
    averaged over tasks; (..., len(taus))."""
    taus = np.asarray(taus, dtype=float)
    return np.mean([(np.atleast_2d(t)[..., :, None] > taus).mean(-2) for t in tasks], axis=0)


# ------------------------------------------------------------------ the bootstrap
def _resample(tasks: Tasks, reps: int, rng: np.random.Generator) -> Tasks:
    """``reps`` stratified resamples: within each task, its runs drawn with replacement."""
    return [t[rng.integers(0, t.size, size=(reps, t.size))] for t in tasks]


def interval(statistic: Callable[..., np.ndarray], *groups: Tasks, reps: int = 2000,
             confidence: float = 0.95, seed: int = 0) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray]:
    """The point estimate of ``statistic(*groups)`` and its percentile stratified
    bootstrap interval (each group resampled independently, task by task)."""
    rng = np.random.default_rng(seed)
    point = np.squeeze(np.asarray(statistic(*groups)), 0)  # the one "resample": the data
    samples = np.asarray(statistic(*[_resample(g, reps, rng) for g in groups]))
    alpha = (1 - confidence) / 2
    lo, hi = np.quantile(samples, [alpha, 1 - alpha], axis=0)
    return point, lo, hi


# ------------------------------------------------------------------ runs and scores
@dataclass
class Run:
    path: Path
    group: str
    algo: str
    env: str
    seed: int
    score: float  # raw: the mean of the last evaluations


def references(path: str | None = None) -> dict[str, dict]:
    """{env: {"random": r, "reference": z}}: the built-in table, or a JSON file like it."""
    if path is None:
        text = (resources.files("rlfoundations") / "presets" / "reference_scores.json"
                ).read_text()
    else:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"--references {path}: no such file")
        text = p.read_text()
    try:
        table = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--references {path}: not valid JSON ({exc})") from None
    if not isinstance(table, dict):
        raise ValueError(f"--references {path}: expected {{ENV: {{\"random\": R, "
                         "\"reference\": Z}}}")
    out = {}
    for env, ref in table.items():
        if env.startswith("_"):
            continue
        if not (isinstance(ref, dict) and all(isinstance(ref.get(k), int | float)
                                              for k in ("random", "reference"))
                and ref["reference"] != ref["random"]):
            raise ValueError(f"references {env}: expected {{\"random\": R, \"reference\": Z}}"
                             " with Z != R")
        out[env] = {"random": float(ref["random"]), "reference": float(ref["reference"])}
    return out


def _score(run: Path, last: int) -> float:
    from rlfoundations.runs import read_progress

    evals = [r["eval_mean"] for r in read_progress(run, "eval")
             if isinstance(r["eval_mean"], int | float) and math.isfinite(r["eval_mean"])]
    return float(np.mean(evals[-last:])) if evals else float("nan")


def find_runs(paths: Sequence[str], last: int = 1) -> tuple[list[Run], list[str]]:
    """The runs under ``paths`` (run directories, sweep or tune folders; ``NAME=PATH`` names
    the group of the runs under PATH, else a run's group is its algorithm), and the run
    directories left out (unfinished, failed or without an evaluation), each with why."""
    runs, skipped = [], []
    for item in paths:
        name, sep, where = item.partition("=")
        if not sep or not name or "/" in name:
            name, where = "", item
        root = Path(where)
        if not root.exists():
            raise FileNotFoundError(f"{where}: no such run directory or folder")
        found = sorted(p.parent for p in root.rglob("summary.json")) if root.is_dir() else []
        if not found:
            raise ValueError(f"{where}: no run directory (a folder with summary.json) in it")
        for run in found:
            try:
                summary = json.loads((run / "summary.json").read_text())
                config = json.loads((run / "config.json").read_text())
            except (OSError, ValueError) as exc:
                skipped.append(f"{run}: unreadable ({exc})")
                continue
            if summary.get("interrupted") or summary.get("error"):
                skipped.append(f"{run}: " + ("interrupted" if summary.get("interrupted") else
                                             f"stopped: {summary['error']}"))
                continue
            score = _score(run, last)
            if not math.isfinite(score):
                skipped.append(f"{run}: no finite evaluation")
                continue
            runs.append(Run(run, name or str(config.get("algo")), str(config.get("algo")),
                            str(config.get("env")), int(config.get("seed", 0)), score))
    return runs, skipped


@dataclass
class Report:
    groups: dict[str, dict] = field(default_factory=dict)
    comparisons: dict[str, dict] = field(default_factory=dict)
    envs: list[str] = field(default_factory=list)
    normalized: bool = True
    skipped: list[str] = field(default_factory=list)
    profile_taus: list[float] = field(default_factory=list)
    profiles: dict[str, list[list[float]]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)


def group_scores(runs: list[Run], refs: dict[str, dict] | None) -> tuple[dict[str, Tasks],
                                                                         list[str]]:
    """{group: one array of (normalized) scores per env}, and the envs in that order. Every
    group must have runs on the same envs (the metrics average over them)."""
    envs = sorted({r.env for r in runs})
    if refs is not None:
        missing = [e for e in envs if e not in refs]
        if missing:
            raise ValueError(f"no reference scores for {missing[0]}: give them with "
                             "--references FILE ({ENV: {\"random\": R, \"reference\": Z}}), "
                             "or report raw scores with --no-normalize")
    scores: dict[str, Tasks] = {}
    for group in dict.fromkeys(r.group for r in runs):
        tasks = []
        for env in envs:
            x = np.array([r.score for r in runs if r.group == group and r.env == env])
            if x.size == 0:
                raise ValueError(f"group {group!r} has no run on {env} (every group needs "
                                 "runs on every env of the report)")
            if refs is not None:
                x = (x - refs[env]["random"]) / (refs[env]["reference"] - refs[env]["random"])
            tasks.append(x)
        scores[group] = tasks
    return scores, envs


def report(paths: Sequence[str], last: int = 1, reps: int = 2000, baseline: str | None = None,
           references_file: str | None = None, normalize: bool = True, seed: int = 0,
           plot: str | Path | None = None) -> Report:
    """The rliable statistics of the runs under ``paths``, by group (see :func:`find_runs`);
    ``plot``: write the performance profiles there."""
    if last < 1 or reps < 1:
        raise ValueError(f"last and reps must be >= 1 (got {last}, {reps})")
    runs, skipped = find_runs(paths, last)
    if not runs:
        raise ValueError("no finished run with an evaluation: " + "; ".join(skipped[:3]))
    scores, envs = group_scores(runs, references(references_file) if normalize else None)
    if baseline is not None and baseline not in scores:
        raise ValueError(f"--baseline {baseline!r} is not a group; the groups: "
                         f"{', '.join(scores)}")
    out = Report(envs=envs, normalized=normalize, skipped=skipped)
    for name, tasks in scores.items():
        g: dict = {"runs": int(sum(t.size for t in tasks)),
                   "runs_by_env": {e: int(t.size) for e, t in zip(envs, tasks, strict=True)}}
        for metric, fn in METRICS.items():
            pt, lo, hi = interval(fn, tasks, reps=reps, seed=seed)
            g[metric] = [float(pt), float(lo), float(hi)]
        g["raw_mean_by_env"] = {e: float(np.mean([r.score for r in runs if r.group == name
                                                  and r.env == e])) for e in envs}
        out.groups[name] = g
    names = list(scores)
    pairs = ([(x, baseline) for x in names if x != baseline] if baseline else
             [(x, y) for i, x in enumerate(names) for y in names[i + 1:]])
    for x, y in pairs:
        p = interval(probability_of_improvement, scores[x], scores[y], reps=reps, seed=seed)
        d = interval(lambda a, b: mean(a) - mean(b), scores[x], scores[y], reps=reps,
                     seed=seed)
        out.comparisons[f"{x} > {y}"] = {"probability_of_improvement": [float(v) for v in p],
                                         "mean_difference": [float(v) for v in d]}
    allx = np.concatenate([t for tasks in scores.values() for t in tasks])
    taus = np.linspace(min(0.0, allx.min()), max(1.0, allx.max()), 41)
    out.profile_taus = [float(t) for t in taus]
    for name, tasks in scores.items():
        pt, lo, hi = interval(lambda t: profile(t, taus), tasks, reps=reps, seed=seed)
        out.profiles[name] = [pt.tolist(), lo.tolist(), hi.tolist()]
    if plot is not None:
        profile_plot(out, plot)
    return out


def profile_figure(r: Report):
    """The performance profiles with their 95% bands, as a matplotlib Figure (shown as is
    in a notebook; no pyplot, so the caller's backend is left as it is)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.8))
    ax = fig.subplots()
    for i, (name, (pt, lo, hi)) in enumerate(r.profiles.items()):
        ax.plot(r.profile_taus, pt, color=f"C{i}", label=name)
        ax.fill_between(r.profile_taus, lo, hi, color=f"C{i}", alpha=0.2)
    ax.set_xlabel("normalized score tau" if r.normalized else "score tau")
    ax.set_ylabel("fraction of runs with score > tau")
    ax.set_title(f"performance profiles ({', '.join(r.envs)})", fontsize=9)
    ax.legend()
    fig.tight_layout()
    return fig


def profile_plot(r: Report, path: str | Path) -> None:
    """The performance profiles written to ``path`` (PNG)."""
    import io

    from rlfoundations.runs import atomic_write

    buf = io.BytesIO()
    profile_figure(r).savefig(buf, format="png", dpi=100)
    atomic_write(path, buf.getvalue())
