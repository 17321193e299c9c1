"""``rlf tune ALGO --env ENV --trials N --budget STEPS``: Optuna over the algorithm's search
space, the trials as processes (or Ray tasks), the best trial written as a preset
(rlfoundations.experiments.tune)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, Literal

import tyro
from annotated_types import Gt

from rlfoundations.settings import Count, Seed, check


@dataclass
class TuneArgs:
    """Tune an algorithm's settings on one env with Optuna; the best as a preset file."""

    algo: tyro.conf.Positional[Literal["reinforce", "a2c", "ppo"]]
    """The algorithm."""
    env: str = "CartPole-v1"
    """Gymnasium environment id."""
    trials: Count = 20
    """Finished trials the study ends with (a rerun of the same command continues to it)."""
    budget: Count | None = None
    """Each run's budget: env steps (episodes for reinforce); default: the preset's."""
    seeds: Count = 1
    """Seeds per trial (0 .. seeds-1, the same for every trial); the objective is their
    mean."""
    last: Count = 3
    """Objective: the mean of a run's last this many deterministic evaluations."""
    eval_every: Count | None = None
    """Evaluate every this many env steps (the pruner's steps; default: a tenth of the
    budget, or the preset's for reinforce)."""
    eval_episodes: Count | None = None
    """Episodes per evaluation (default: the preset's)."""
    sampler: Literal["tpe", "random", "qmc", "gp", "cmaes"] = "tpe"
    """Optuna sampler."""
    pruner: Literal["median", "halving", "none"] = "median"
    """Stop unpromising trials early: median, successive halving, or none."""
    space: str | None = None
    """Search space, a JSON file {"lr": {"low": 1e-5, "high": 1e-2, "log": true},
    "n_epochs": {"choices": [5, 10]}} (default: the algorithm's built-in one)."""
    set: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """A fixed setting KEY=VALUE for every run (repeatable; a parameter of the search space
    so fixed is not searched); values are JSON or text."""
    preset: str | None = None
    """The preset the trials start from (default: the built-in one for --env)."""
    workers: Count = 2
    """Runs in parallel (processes, or Ray tasks)."""
    backend: Literal["local", "ray"] = "local"
    """local processes, or a Ray cluster."""
    ray_address: str | None = None
    """Address of an existing Ray cluster (default: start a local one)."""
    out: str | None = None
    """Output folder: study.db, trials.csv, best.json, ... (default: tunes/ALGO-ENV)."""
    seed: Seed = 0
    """Seed of the sampler."""
    timeout: Annotated[float, Gt(0)] | None = None
    """Seconds after which no new trial starts (the running ones finish)."""
    quiet: bool = False
    """No progress bar."""


def main(argv: list[str], prog: str) -> int:
    from rich.console import Console
    from rich.table import Table

    from rlfoundations.cli.experiment import _pairs, _value
    from rlfoundations.experiments.tune import TuneSettings, tune

    a = check(tyro.cli(TuneArgs, args=argv, prog=prog))
    values = {k: v for k, v in dataclasses.asdict(a).items() if k != "quiet"}
    values["set"] = {k: _value(v) for k, v in _pairs(a.set, "--set").items()}
    summary = tune(TuneSettings(**values), progress=not a.quiet)
    out = summary["out"]
    console = Console()
    table = Table(title=f"{a.algo} on {a.env}: {summary['trials']} trials "
                  f"({', '.join(f'{n} {k}' for k, n in summary['states'].items())})")
    for col in ("parameter", "best", "importance"):
        table.add_column(col, justify="right")
    best = summary["best_settings"] or {}
    imp = summary["importances"]
    import json

    for name in sorted(best, key=lambda k: -imp.get(k, -1.0)):
        if name in imp:
            table.add_row(name, json.dumps(best[name]), f"{imp[name]:.3f}")
    console.print(table)
    if summary["best_trial"] is None:
        print(f"no trial finished; see {out}/trials.csv")
        return 1
    overhead = summary["tuner_overhead"]
    print(f"best: trial {summary['best_trial']}, objective {summary['best_value']:.4g}; "
          f"tuner time {100 * overhead:.2f}% of the trials' training time" if overhead
          is not None else "")
    print(f"preset: {out}/best.json (rlf train {a.algo} --env {a.env} --preset "
          f"{out}/best.json); all trials: {out}/trials.csv; history: {out}/history.png")
    return 0
