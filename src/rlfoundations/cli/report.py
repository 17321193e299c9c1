"""``rlf report RUN_DIRS... | SWEEP_DIR``: the runs' scores in rliable's terms
(rlfoundations.experiments.report): IQM, median, mean and optimality gap of normalized scores
with stratified bootstrap 95% intervals, the probability of improvement between groups, and
performance profiles as a plot."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from rlfoundations.settings import Count, Seed, check


@dataclass
class ReportArgs:
    """Report runs grouped by algorithm (or NAME=PATH) and env, as rliable recommends."""

    paths: tyro.conf.Positional[tuple[str, ...]]
    """Run directories, or folders of them (a sweep, a tune); NAME=PATH names the group of
    the runs under PATH (default: a run's algorithm)."""
    last: Count = 1
    """A run's score: the mean of its last this many evaluations."""
    baseline: str | None = None
    """Compare every other group with this one (default: every pair)."""
    references: str | None = None
    """JSON file {ENV: {"random": R, "reference": Z}} (default: the built-in table: random
    actions, and the RL Zoo's published PPO scores)."""
    no_normalize: bool = False
    """Report raw scores (no references needed)."""
    reps: Count = 2000
    """Bootstrap resamples."""
    seed: Seed = 0
    """Seed of the bootstrap."""
    out: str = "report"
    """Output folder: report.json and profiles.png."""
    json: bool = False
    """Print the report as one JSON object."""


def _ci(v: list[float]) -> str:
    return f"{v[0]:.3f} [{v[1]:.3f}, {v[2]:.3f}]"


def main(argv: list[str], prog: str) -> int:
    import json

    from rich.console import Console
    from rich.table import Table

    from rlfoundations.experiments.report import report
    from rlfoundations.runs import clean_json, write_json

    a = check(tyro.cli(ReportArgs, args=argv, prog=prog))
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    r = report(a.paths, a.last, a.reps, a.baseline, a.references, not a.no_normalize, a.seed,
               plot=out / "profiles.png")
    doc = clean_json(r.as_dict())
    write_json(out / "report.json", doc)
    if a.json:
        print(json.dumps(doc))
        return 0
    what = "normalized scores" if r.normalized else "raw scores"
    table = Table(title=f"{what} on {', '.join(r.envs)} (95% stratified bootstrap intervals)")
    for col in ("group", "runs", "IQM", "median", "mean", "optimality gap"):
        table.add_column(col, justify="right")
    for name, g in r.groups.items():
        table.add_row(name, str(g["runs"]), _ci(g["iqm"]), _ci(g["median"]), _ci(g["mean"]),
                      _ci(g["optimality_gap"]) if r.normalized else "-")
    console = Console()
    console.print(table)
    for pair, c in r.comparisons.items():
        console.print(f"P({pair}) = {_ci(c['probability_of_improvement'])}; mean "
                      f"difference {_ci(c['mean_difference'])}")
    for line in r.skipped[:5]:
        print(f"left out: {line}")
    if len(r.skipped) > 5:
        print(f"... and {len(r.skipped) - 5} more left out (report.json lists them)")
    print(f"report.json and profiles.png in {out}")
    return 0
