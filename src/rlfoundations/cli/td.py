"""``rlf td ALGO --env NAME``: tabular TD learning, every run measured against the exact
answer.

Control algorithms (sarsa, q-learning, expected-sarsa, double-q, n-step-sarsa, soft-q)
report the online return, ||Q - Q*||_inf and the exact value of each run's greedy policy at
the start against V*; prediction algorithms (mc, td0, n-step-td, td-lambda) the RMS error
of V against the exact V^pi of --policy. Figures are means over the runs with bootstrap
95% intervals; --out writes the curves as CSV and a plot.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from rlfoundations.td.control import CONTROL_ALGOS
from rlfoundations.td.schedules import Schedule

TDAlgo = Literal["sarsa", "q-learning", "expected-sarsa", "double-q", "n-step-sarsa", "soft-q",
                 "mc", "td0", "n-step-td", "td-lambda"]


@dataclass
class TDSettings:
    """Learn V or Q from samples on a tabular MDP, N runs at once, against the exact answer."""

    algo: Annotated[TDAlgo, tyro.conf.Positional]
    """control: sarsa, q-learning, expected-sarsa, double-q, n-step-sarsa, soft-q;
    prediction: mc, td0, n-step-td, td-lambda"""
    env: str = "cliffwalking"
    """a built-in MDP (rlf mdp list), a JSON file, or a Gymnasium toy-text id (FrozenLake-v1)"""
    gamma: float | None = None
    """discount factor (default: the MDP's own)"""
    preset: str | None = None
    """control: settings for this MDP and algorithm (default: the built-in preset of the MDP,
    if it has one, docs/td.md); a built-in MDP name, a JSON file of settings, or 'none'.
    Every option given overrides it"""
    runs: int = 100
    """independent runs, stepped together"""
    episodes: int | None = None
    """episodes per run (default: the preset's budget, else 500)"""
    alpha: str | None = None
    """step size, a number or a schedule as --epsilon (with --omega: alpha / N(s,a)^omega);
    default: the preset's, else 0.1"""
    omega: float | None = None
    """step sizes alpha / N(s,a)^omega, omega in (0.5, 1], or 0 for alpha alone (default: the
    preset's, else 0)"""
    behaviour: Literal["epsilon-greedy", "softmax"] | None = None
    """control: the behaviour policy built from Q (default: the preset's, else
    epsilon-greedy)"""
    epsilon: str | None = None
    """exploration: a number, linear:START:END:EPISODES or exponential:START:FLOOR:DECAY
    (default: the preset's, else 0.1)"""
    temperature: str | None = None
    """softmax temperature (a schedule as --epsilon); soft-q's tau is its first value
    (default: the preset's, else 1.0)"""
    n: int | None = None
    """steps of n-step-sarsa and n-step-td (default: the preset's, else 1)"""
    q_init: float | None = None
    """control: initial Q of every available pair (default: the preset's, else 0)"""
    lam: float = 0.9
    """lambda of td-lambda"""
    traces: Literal["accumulating", "replacing"] = "accumulating"
    """td-lambda's eligibility traces"""
    first_visit: bool = False
    """mc: first-visit (default: every-visit)"""
    policy: Literal["random", "optimal"] = "random"
    """prediction: the policy whose V^pi is learned (uniform random, or greedy of Q*)"""
    eval_every: int | None = None
    """control: exact value of every run's greedy policy every this many episodes (default:
    the preset's, else 50)"""
    max_episode_steps: int = 10_000
    """cut an episode after this many steps (it then bootstraps)"""
    seed: int = 0
    out: str | None = None
    """write curves.csv and curves.png (and summary.json) into this folder"""
    json: bool = False
    """print one JSON object instead of a table"""


def main(argv: list[str], prog: str) -> int:
    s = tyro.cli(TDSettings, args=argv, prog=prog)
    from rlfoundations.mdp.examples import from_gymnasium, load_mdp

    try:
        mdp = load_mdp(s.env)
    except ValueError:
        if ":" in s.env or "-v" not in s.env:
            raise
        mdp = from_gymnasium(s.env, 0.99 if s.gamma is None else s.gamma)
    if s.gamma is not None:
        mdp = mdp.with_gamma(s.gamma)
    summary, curves = _control(mdp, s) if s.algo in CONTROL_ALGOS else _prediction(mdp, s)
    if s.out:
        _write(Path(s.out), summary, curves, s)
    if s.json:
        print(json.dumps(summary))
    else:
        _print_table(summary)
    return 0


def _schedule(value) -> float | Schedule:
    """A number (constant) as a float, any other schedule text as a Schedule."""
    sch = Schedule.parse(value)
    return sch.start if sch.kind == "constant" else sch


def _ci(x: np.ndarray) -> list[float]:
    from rlfoundations.stats import bootstrap_ci

    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return [float("nan"), float("nan")]
    lo, hi = bootstrap_ci(x)
    return [float(lo), float(hi)]


DEFAULTS: dict[str, object] = {
    "episodes": 500, "alpha": 0.1, "omega": None, "behaviour": "epsilon-greedy",
    "epsilon": "0.1", "temperature": "1.0", "n": 1, "q_init": 0.0, "eval_every": 50}
"""What an option left out is when no preset gives it."""


def _control(mdp, s: TDSettings) -> tuple[dict, dict[str, np.ndarray]]:
    from rlfoundations.td import Schedule, learn_q
    from rlfoundations.td.presets import preset_for

    given = {k: getattr(s, k) for k in DEFAULTS if getattr(s, k) is not None}
    preset = preset_for(mdp, s.algo, s.preset)
    values = {**DEFAULTS, **preset, **given}
    values["alpha"] = _schedule(values["alpha"])
    for k in ("epsilon", "temperature"):
        values[k] = Schedule.parse(values[k])
    s.episodes = int(values["episodes"])
    res = learn_q(mdp, preset="none", algo=s.algo, runs=s.runs, seed=s.seed,
                  max_episode_steps=s.max_episode_steps, **values)
    tail = max(1, s.episodes // 10)
    online = np.nanmean(res.returns[:, -tail:], axis=1)
    final_err = res.q_error[:, -1]
    value = res.greedy_value[:, -1]
    gap = np.abs(res.V_star_start) * 0.01 + 1e-9
    within = np.isfinite(value) & (res.V_star_start - value <= gap)
    summary = {
        "algo": s.algo, "mdp": mdp.name, "runs": s.runs, "episodes": s.episodes,
        "online_return_last_10pct": float(online.mean()),
        "online_return_last_10pct_ci": _ci(online),
        "q_error_inf": float(np.nanmean(final_err)), "q_error_inf_ci": _ci(final_err),
        "greedy_value_at_start": float(np.nanmean(value)), "greedy_value_at_start_ci": _ci(value),
        "v_star_at_start": res.V_star_start,
        "runs_within_1pct_of_v_star": float(within.mean()),
        "runs_whose_greedy_policy_never_ends": int(np.isnan(value).sum()),
        "settings": {k: v if v is None or isinstance(v, int | float | str) else str(v)
                     for k, v in values.items()}}
    curves = {"episode": np.arange(1, s.episodes + 1),
              "online_return": np.nanmean(res.returns, axis=0),
              "q_error_inf": np.nanmean(res.q_error, axis=0)}
    evals = {"eval_episode": res.eval_episodes,
             "greedy_value": np.nanmean(res.greedy_value, axis=0)}
    return summary, curves | {f"_{k}": v for k, v in evals.items()}


def _prediction(mdp, s: TDSettings) -> tuple[dict, dict[str, np.ndarray]]:
    from rlfoundations.mdp.policies import greedy_policy, uniform_policy
    from rlfoundations.td import optimal_q
    from rlfoundations.td.prediction import predict_v

    pi = (uniform_policy(mdp.q_mask) if s.policy == "random"
          else greedy_policy(optimal_q(mdp)[0], mdp.q_mask))
    alpha = _schedule(s.alpha if s.alpha is not None else DEFAULTS["alpha"])
    if not isinstance(alpha, float):
        raise ValueError(f"--alpha of {s.algo}: a number (prediction has no step-size "
                         f"schedule), got {s.alpha!r}")
    s.episodes = s.episodes if s.episodes is not None else 500
    res = predict_v(mdp, pi, s.algo, runs=s.runs, episodes=s.episodes,  # type: ignore[arg-type]
                    alpha=alpha, n=s.n if s.n is not None else 1, lam=s.lam, traces=s.traces,
                    first_visit=s.first_visit, seed=s.seed,
                    max_episode_steps=s.max_episode_steps)
    final = res.rms[:, -1]
    summary = {"algo": s.algo, "mdp": mdp.name, "runs": s.runs, "episodes": s.episodes,
               "policy": s.policy, "rms_error": float(np.nanmean(final)),
               "rms_error_ci": _ci(final)}
    return summary, {"episode": np.arange(1, s.episodes + 1),
                     "rms_error": np.nanmean(res.rms, axis=0)}


def _print_table(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{summary['algo']} on {summary['mdp']}: {summary['runs']} runs x "
                        f"{summary['episodes']} episodes (95% bootstrap intervals)")
    table.add_column("figure")
    table.add_column("mean", justify="right")
    table.add_column("95% interval", justify="right")
    for key, value in summary.items():
        if key.endswith("_ci") or not isinstance(value, float):
            continue
        ci = summary.get(f"{key}_ci")
        shown = "" if not ci else f"[{ci[0]:.4g}, {ci[1]:.4g}]"
        table.add_row(key.replace("_", " "), f"{value:.4g}", shown)
    Console().print(table)


def _write(out: Path, summary: dict, curves: dict[str, np.ndarray], s: TDSettings) -> None:
    from rlfoundations.runs import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    main = {k: v for k, v in curves.items() if not k.startswith("_")}
    names = list(main)
    rows = [",".join(names)] + [",".join(f"{main[n][i]:.6g}" for n in names)
                                for i in range(len(main["episode"]))]
    atomic_write(out / "curves.csv", "\n".join(rows) + "\n")
    atomic_write(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    import io

    from matplotlib.figure import Figure  # no pyplot: the caller's backend is left alone

    metrics = [n for n in names if n != "episode"]
    fig = Figure(figsize=(5 * len(metrics), 3.6), layout="constrained")
    for ax, name in zip(fig.subplots(1, len(metrics), squeeze=False)[0], metrics, strict=True):
        ax.plot(main["episode"], main[name])
        ax.set_xlabel("episode")
        ax.set_ylabel(name.replace("_", " "))
        ax.set_title(f"{s.algo} on {summary['mdp']} ({s.runs} runs)")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write(out / "curves.png", buf.getvalue())
