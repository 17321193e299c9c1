"""``rlf experiment variance|gradient-variance`` and ``rlf sweep ALGO``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
import tyro
from annotated_types import Ge, Le
from rich.console import Console
from rich.table import Table

from rlfoundations.runs import clean_json
from rlfoundations.settings import MAX_COUNT, Count, NonNegative, Seed, SeedCount, Unit, check


def _fmt_summary(d: dict) -> str:
    return f"{d['mean']:.1f} [{d['ci_low']:.1f}, {d['ci_high']:.1f}]"


def variance_main(argv: list[str], prog: str) -> int:
    from rlfoundations.experiments.variance import VarianceSettings, run

    s = check(tyro.cli(VarianceSettings, args=argv, prog=prog))
    result = run(s)
    console = Console()
    if "failed" in result:
        for r in result["failed"]:
            print(f"{r.get('status')}: {r['label']} seed {r['seed']}: "
                  f"{r.get('error', 'did not finish')}")
        print(f"{len(result['failed'])} run(s) did not finish, so no statistics; "
              "rerun the same command to retry them")
        return 1
    table = Table(title=f"REINFORCE on {s.env}, {s.seeds} seeds x {s.episodes} episodes")
    for col in ("returns", f"final (last {s.last}) mean [95% CI]", "IQM", "std across seeds",
                "all episodes mean [95% CI]"):
        table.add_column(col, justify="right")
    for arm, r in result["arms"].items():
        f, a = r["final"], r["auc"]
        table.add_row(arm, _fmt_summary(f), f"{f['iqm']:.1f}", f"{f['std']:.1f}", _fmt_summary(a))
    console.print(table)
    c = result["comparison_final"]
    console.print(f"final: normalized - raw = {c['mean_difference']:.1f}; Welch p = "
                  f"{c['welch_p']:.3g}, Mann-Whitney p = {c['mannwhitney_p']:.3g}, paired "
                  f"Wilcoxon p = {c['wilcoxon_p']:.3g}, Levene (equal spread) p = "
                  f"{c['levene_p']:.3g}, Cohen's d = {c['cohens_d']:.2f}")
    if "gradient_probe" in result:
        _print_probe(console, result["gradient_probe"], "at the initial policy")
    console.print(f"curves: {result['plot']}; numbers: {s.out}/variance.json")
    return 0


def _print_probe(console: Console, probe: dict, where: str) -> None:
    ep = probe["_episodes"]
    table = Table(title=f"policy-gradient estimators {where} ({ep['count']} episodes, mean "
                  f"return {ep['mean_return']:.1f})")
    for col in ("estimator", "||E g||", "E||g - E g||^2", "relative variance", "mean cosine"):
        table.add_column(col, justify="right")
    for name, r in probe.items():
        if not name.startswith("_"):
            table.add_row(name, f"{r['mean_norm']:.3g}", f"{r['total_variance']:.3g}",
                          f"{r['relative_variance']:.3g}", f"{r['mean_cosine']:.3f}")
    console.print(table)


@dataclass
class ProbeSettings:
    """Measure the variance of policy-gradient estimators at fixed parameters."""

    env: str = "CartPole-v1"
    """Gymnasium environment id."""
    episodes: Annotated[int, Ge(2), Le(MAX_COUNT)] = 128
    """Episodes sampled (one gradient per episode per estimator; >= 2 for a variance)."""
    seed: Seed = 0
    """Seed of the fresh policy and of the episodes."""
    gamma: Unit | None = None
    """Discount factor (default: 0.99, a run's own, or the MDP's own)."""
    run_dir: str | None = None
    """Probe this run's trained policy instead of a fresh one."""
    allow_import: tuple[str, ...] = ()
    """Modules that the run's env id (``module:Env-v0``, from its config.json) may import."""
    mdp: str | None = None
    """Probe a tabular MDP instead (built-in name or JSON file): a softmax policy, each
    estimator against the exact gradient."""
    theta_scale: NonNegative = 0.0
    """Tabular: logits theta ~ N(0, scale^2) (0: the uniform policy)."""
    json: bool = False
    """Print the numbers as one JSON object."""


def gradient_main(argv: list[str], prog: str) -> int:
    from rlfoundations.evaluate import load_policy
    from rlfoundations.experiments.gradient_probe import probe

    s = check(tyro.cli(ProbeSettings, args=argv, prog=prog))
    if s.mdp is not None:
        return _tabular_probe(s)
    policy, env, gamma = None, s.env, 0.99
    if s.run_dir:
        from rlfoundations.envs import allow_import

        allow_import(list(s.allow_import))
        policy, config = load_policy(s.run_dir)
        env, gamma = config["env"], config.get("gamma", gamma)
    result = probe(env, s.episodes, s.seed, gamma if s.gamma is None else s.gamma, policy)
    if s.json:
        print(json.dumps(clean_json(result)))
    else:
        _print_probe(Console(), result, f"on {env}" + (f" ({s.run_dir})" if s.run_dir else ""))
    return 0


def _tabular_probe(s: ProbeSettings) -> int:
    from rlfoundations.mdp.examples import load_mdp
    from rlfoundations.mdp.gradient import estimator_report

    assert s.mdp is not None
    mdp = load_mdp(s.mdp)
    if s.gamma is not None:
        mdp = mdp.with_gamma(s.gamma)
    theta = np.random.default_rng(s.seed).normal(size=(mdp.S, mdp.A)) * s.theta_scale
    report = estimator_report(mdp, theta, s.episodes, seed=s.seed)
    if s.json:
        print(json.dumps(clean_json(report)))
        return 0
    ex = report["_exact"]
    table = Table(title=f"REINFORCE estimators on {mdp.name} (gamma {mdp.gamma:g}) vs the exact "
                  f"gradient, ||grad J|| = {ex['grad_norm']:.4g}, {s.episodes} episodes")
    for col in ("weights w_t", "||mean g - grad J||", "noise level", "E||g - E g||^2",
                "E||g - grad J||^2"):
        table.add_column(col, justify="right")
    names = {"discounted": "gamma^t G_t", "lesson": "G_t (lesson)",
             "baseline": "gamma^t (G_t - V(s_t))"}
    for key, label in names.items():
        r = report[key]
        table.add_row(label, f"{r['bias']:.4g}", f"{r['bias_se']:.4g}",
                      f"{r['total_variance']:.4g}", f"{r['mse']:.4g}")
    Console().print(table)
    print("A bias well above the noise level is real: the lesson's G_t drops gamma^t.")
    return 0


@dataclass
class SweepSettings:
    """A grid of settings x seeds; local processes by default, Ray with --backend ray."""

    algo: tyro.conf.Positional[Literal["reinforce", "a2c", "ppo"]]
    """The algorithm."""
    grid: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """An axis KEY=V1,V2,... (repeatable); values are JSON (true, 0.001, [64,64]) or text."""
    set: Annotated[list[str], tyro.conf.UseAppendAction] = field(default_factory=list)
    """A fixed setting KEY=VALUE for every run (repeatable)."""
    seeds: SeedCount = 3
    """Seeds per configuration (0 .. seeds-1)."""
    workers: Count = 2
    """Runs in parallel."""
    backend: Literal["local", "ray"] = "local"
    """local processes, or a Ray cluster."""
    ray_address: str | None = None
    """Address of an existing Ray cluster (default: start a local one)."""
    out: str = "sweeps/sweep"
    """Output folder: one run directory per job, and sweep.json."""


def _split_top(text: str) -> list[str]:
    """Split on commas that are not inside brackets: "1,[64,64]" -> ["1", "[64,64]"]."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += ch in "[{"
        depth -= ch in "]}"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    return [*parts, cur]


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _pair(item: str, flag: str) -> tuple[str, str]:
    if "=" not in item:
        raise ValueError(f"{flag} {item!r}: expected KEY=VALUE")
    key, value = item.split("=", 1)
    return key.strip().replace("-", "_"), value


def _pairs(items: list[str], flag: str) -> dict[str, str]:
    pairs: dict[str, str] = {}
    for item in items:
        key, value = _pair(item, flag)
        if key in pairs:
            raise ValueError(f"{flag} {key} is given twice; give each setting once")
        pairs[key] = value
    return pairs


def sweep_main(argv: list[str], prog: str) -> int:
    from rlfoundations.experiments.sweep import grid, make_jobs, run_jobs, status_of
    from rlfoundations.trainer import settings_for

    s = check(tyro.cli(SweepSettings, args=argv, prog=prog))
    common = {k: _value(v) for k, v in _pairs(s.set, "--set").items()}
    configs = grid(_grid_axes(s.grid))
    jobs = make_jobs(s.algo, configs, range(s.seeds), s.out, common)  # names checked here
    for config in configs:  # fail before starting anything: every setting is checked here
        settings_for(s.algo, **common, **config)
    results = run_jobs(jobs, s.out, s.workers, s.backend, ray_address=s.ray_address)
    table, failures = _sweep_table(s, configs, results)
    Console().print(table)
    for r in failures:
        tb = f"; traceback in {r['run_dir']}/traceback.txt" if status_of(r) == "failed" else ""
        print(f"{status_of(r)}: {r['label']} seed {r['seed']}: "  # one line each: greppable
              f"{r.get('error', 'did not finish')}{tb}")
    missing = s.seeds * len(configs) - len(results)
    print(f"runs and sweep.json in {s.out}"
          + (f"; {len(failures) + missing} job(s) did not finish: rerun the same command to "
             "retry them" if failures or missing else ""))
    return 1 if failures or missing else 0


def _grid_axes(items: list[str]) -> dict[str, list]:
    """--grid KEY=V1,V2,... as {KEY: [V1, V2, ...]}; a value given twice is an error naming
    it as it was typed (0.001 and 1e-3)."""
    axes: dict[str, list] = {}
    for k, vals in _pairs(items, "--grid").items():
        texts = _split_top(vals)
        axes[k] = [_value(v) for v in texts]
        seen: dict[str, str] = {}
        for text, v in zip(texts, axes[k], strict=True):
            key = json.dumps(v, sort_keys=True)
            if key in seen:
                raise ValueError(f"--grid {k}: {seen[key]} and {text} are the same value; "
                                 "give each value once")
            seen[key] = text
    return axes


def _sweep_table(s: SweepSettings, configs: list[dict],
                 results: list[dict]) -> tuple[Table, list[dict]]:
    """A row per configuration, over its seeds; and the results that did not finish."""
    from rlfoundations.experiments.sweep import label_of, status_of

    table = Table(title=f"{s.algo} sweep: {len(configs)} configurations x {s.seeds} seeds")
    table.add_column("configuration", overflow="fold")
    for col in ("solved", "median steps to solve", "final eval median [IQR]", "median train s",
                "failed"):
        table.add_column(col, justify="right")
    failures = []
    for config in configs:
        rs = [r for r in results if r["label"] == label_of(config)]
        bad = [r for r in rs if status_of(r) not in ("ok", "diverged")]
        failures += bad
        table.add_row(label_of(config), *_sweep_row([r for r in rs if r not in bad], len(bad)))
    return table, failures


def _sweep_row(rs: list[dict], failed: int) -> list[str]:
    """One configuration's cells over its finished runs ``rs``: solved (and diverged), median
    steps to solve, final evaluation median [IQR], median training seconds, failed runs."""
    from rlfoundations.experiments.sweep import status_of

    evals = np.array([r["final_eval_mean"] for r in rs], dtype=float)
    steps = [r["solved_at_env_steps"] for r in rs if r["solved"]]
    diverged = sum(status_of(r) == "diverged" for r in rs)
    q1, med, q3 = (np.nanpercentile(evals, [25, 50, 75])
                   if np.isfinite(evals).any() else (np.nan,) * 3)
    return [f"{len(steps)}/{len(rs)}" + (f" ({diverged} diverged)" if diverged else ""),
            f"{np.median(steps):,.0f}" if steps else "-",
            f"{med:.1f} [{q1:.1f}, {q3:.1f}]" if rs else "-",
            f"{np.median([r['train_wall_s'] for r in rs]):.2f}" if rs else "-",
            str(failed) if failed else ""]
