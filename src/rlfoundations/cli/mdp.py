"""``rlf mdp list`` and ``rlf mdp solve``: the tabular half on the command line."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import tyro

ARROWS = {"north": "↑", "up": "↑", "south": "↓", "down": "↓", "east": "→", "right": "→",
          "west": "←", "left": "←"}
SMALL = 30  # MDPs with at most this many states also get their Q and A tables


@dataclass
class ListSettings:
    """List the built-in tabular MDPs."""

    json: bool = False
    """print one JSON object instead of a table"""


@dataclass
class SolveSettings:
    """Solve (V*, Q*, greedy policy) or evaluate a policy on a tabular MDP."""

    mdp: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="NAME|FILE")]
    """a built-in name (see `rlf mdp list`) or the path of a JSON file (format in docs/mdp.md)"""
    method: Literal["value-iteration", "policy-iteration", "modified-policy-iteration",
                    "evaluate"] = "value-iteration"
    """solver; `evaluate` computes V^pi and Q^pi of --policy"""
    policy: Literal["uniform", "greedy", "softmax"] = "uniform"
    """policy to evaluate: uniform over available actions, or greedy/softmax of Q*"""
    temperature: float = 1.0
    """softmax temperature (> 0) for --policy softmax"""
    gamma: float | None = None
    """discount factor; default: the MDP's own"""
    tol: float = 1e-6
    """stop when ||V - V*||_inf <= tol is guaranteed (gamma < 1; see docs/mdp.md)"""
    iterations: int | None = None
    """run exactly K sweeps (value iteration, evaluate) or at most K policy improvements
    (K <= 2**63 - 1)"""
    show_trace: bool = False
    """print V_1 .. V_K (value iteration, iterative evaluation)"""
    json: bool = False
    """print one JSON object: V, Q, policy, iterations, residual (and trace)"""
    plot: str | None = None
    """also write a PNG here: V (on the grid, with the policy, for gridworlds), and the
    trace V_k against k with --show-trace"""


def list_main(argv: list[str], prog: str) -> int:
    from rlfoundations.mdp.examples import EXAMPLES

    settings = tyro.cli(ListSettings, args=argv, prog=prog)
    if settings.json:
        print(json.dumps({name: {"states": e.states, "actions": e.actions, "gamma": e.gamma,
                                 "description": e.description} for name, e in EXAMPLES.items()}))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title="built-in MDPs (rlf mdp solve NAME)")
    for col in ("name", "S", "A", "gamma", "description"):
        table.add_column(col, justify="right" if col in ("S", "A", "gamma") else "left")
    for name, e in EXAMPLES.items():
        table.add_row(name, str(e.states), str(e.actions), f"{e.gamma:g}", e.description)
    Console().print(table)
    return 0


def _load(spec: str):
    from rlfoundations.mdp.examples import load_mdp

    return load_mdp(spec)


def _solve(s: SolveSettings):
    from rlfoundations import mdp as M

    if s.tol < 0 or not math.isfinite(s.tol):
        raise ValueError(f"--tol must be a finite number >= 0, got {s.tol}")
    from rlfoundations.settings import MAX_COUNT

    if s.iterations is not None and s.iterations < 0:
        raise ValueError(f"--iterations must be >= 0, got {s.iterations}")
    if s.iterations is not None and s.iterations > MAX_COUNT:
        raise ValueError(f"--iterations must be at most 2**63 - 1 (what numpy counts to), "
                         f"got {s.iterations}")
    model = _load(s.mdp)
    if s.show_trace and s.iterations is not None:
        from rlfoundations.memory import check_fits

        # V_0 .. V_K, (K + 1, S) float64, as a list and then as one array
        check_fits(f"--show-trace of {s.iterations:,} sweeps on {model.S:,} states",
                   (s.iterations + 1) * model.S * 8 * 2,
                   "give fewer --iterations, or leave out --show-trace")
    if s.gamma is not None:
        model = model.with_gamma(s.gamma)
    if s.method == "value-iteration":
        res = M.value_iteration(model, tol=s.tol, trace=s.show_trace, iterations=s.iterations)
    elif s.method == "policy-iteration":
        res = M.policy_iteration(model, max_iter=1000 if s.iterations is None else s.iterations)
    elif s.method == "modified-policy-iteration":
        res = M.modified_policy_iteration(model, tol=s.tol, trace=s.show_trace,
                                          max_iter=100_000 if s.iterations is None
                                          else s.iterations)
    else:
        res = _evaluate(model, s)
    return model, res


def _evaluate(model, s: SolveSettings):
    """V^pi and Q^pi of --policy: exactly, or by sweeps with --iterations or --show-trace."""
    from rlfoundations import mdp as M

    if s.policy == "uniform":
        pi = M.uniform_policy(model.q_mask)
    else:
        Qstar = M.value_iteration(model, tol=s.tol).Q
        pi = (M.greedy_policy(Qstar) if s.policy == "greedy"
              else M.softmax_policy(Qstar, s.temperature))
    iterative = s.iterations is not None or s.show_trace
    return M.policy_evaluation(model, pi, method="iterative" if iterative else "exact",
                               tol=s.tol, iterations=s.iterations, trace=s.show_trace)


def _finite(x: np.ndarray) -> list:
    """A list for JSON with -inf (unavailable actions) as null."""
    return [None if not np.isfinite(v) else float(v) for v in x.ravel()]


def _as_json(model, res, s: SolveSettings) -> str:
    Q = [_finite(row) for row in res.Q]
    doc = {
        "mdp": model.name, "gamma": model.gamma, "method": res.method,
        "states": model.states(), "actions": model.actions(),
        "V": res.V.tolist(), "Q": Q, "policy": res.policy.tolist(),
        "iterations": res.iterations, "residual": res.residual,
        "bound": res.bound if math.isfinite(res.bound) else None,
        "converged": res.converged,
    }
    if s.show_trace and res.trace is not None:
        doc["trace"] = res.trace.tolist()
    return json.dumps(doc, allow_nan=False)


def _fmt(x: float) -> str:
    return "—" if not np.isfinite(x) else f"{x:.4f}"


def _action_symbol(model, a: int) -> str:
    name = model.actions()[a]
    return ARROWS.get(name, name)


def _policy_text(model, pi_row: np.ndarray) -> str:
    best = np.flatnonzero(pi_row >= pi_row.max() - 1e-12)
    if np.isclose(pi_row.max(), 1.0):
        return _action_symbol(model, int(best[0]))
    return " ".join(f"{_action_symbol(model, int(a))}:{pi_row[a]:.2f}" for a in
                    np.flatnonzero(pi_row > 0))


def _print_human(model, res, s: SolveSettings) -> None:
    from rich.console import Console

    con = Console()
    con.print(_headline(model, res, s))
    tables = _grid_tables(model, res) if model.grid is not None else [_state_table(model, res)]
    if s.show_trace and res.trace is not None:
        tables.append(_trace_table(model, res))
    for t in tables:
        con.print(t)


def _headline(model, res, s: SolveSettings) -> str:
    """The MDP, the method, its iterations, residual and bound, in one line."""
    bound = f"{res.bound:.3g}" if math.isfinite(res.bound) else (
        "none (gamma = 1)" if model.gamma == 1 else "none")
    target = "V^pi" if res.method.startswith("evaluate") else "V*"
    return (f"[bold]{model.name}[/]: S={model.S}, A={model.A}, gamma={model.gamma:g}; "
            f"{res.method}: {res.iterations} iteration(s), residual ||TV - V|| = "
            f"{res.residual:.3g}, bound on ||V - {target}|| = {bound}"
            + ("" if res.converged or s.iterations is not None else "  [red](not converged)"))


def _grid_tables(model, res) -> list:
    """V and the policy, each drawn on the MDP's grid."""
    from rich.table import Table

    rows, cols = model.grid
    tables = []
    for title, cell in (("V", lambda i: f"{res.V[i]:.3f}"),
                        ("policy", lambda i: "·" if model.terminal[i]
                         else _policy_text(model, res.policy[i]))):
        t = Table(title=f"{title} on the {rows}x{cols} grid", show_header=False,
                  show_lines=True)
        for _ in range(cols):
            t.add_column(justify="center")
        for r in range(rows):
            t.add_row(*[cell(r * cols + c) for c in range(cols)])
        tables.append(t)
    return tables


def _shown_states(model) -> range:
    """The states a table shows: all of them up to 60, else the first 50."""
    return range(model.S) if model.S <= 60 else range(50)


def _state_table(model, res):
    """A row per state: V and the policy, and Q and A for a small MDP."""
    from rich.table import Table

    small = model.S <= SMALL and model.A <= 6
    t = Table(title="V and policy" + (", Q and A" if small else ""))
    t.add_column("state")
    t.add_column("V", justify="right")
    t.add_column("policy")
    if small:
        for a in model.actions():
            t.add_column(f"Q({a})", justify="right")
        for a in model.actions():
            t.add_column(f"A({a})", justify="right")
    names = model.states()
    for i in _shown_states(model):
        row = [names[i], f"{res.V[i]:.4f}",
               "terminal" if model.terminal[i] else _policy_text(model, res.policy[i])]
        if small:
            row += [_fmt(x) for x in res.Q[i]] + [_fmt(x) for x in res.A[i]]
        t.add_row(*row)
    if model.S > 60:
        t.caption = f"first 50 of {model.S} states; --json prints all"
    return t


def _trace_table(model, res):
    """V_k(s) for k = 1..K, a column each (the first 6 and the last 5 when K > 12)."""
    from rich.table import Table

    K = res.trace.shape[0] - 1
    cols_k = list(range(1, K + 1))
    if K > 12:
        cols_k = cols_k[:6] + cols_k[-5:]
    t = Table(title=f"trace: V_k(s) for k = 1..{K}  (V_0 = 0)")
    t.add_column("state")
    for k in cols_k:
        t.add_column(f"V_{k}", justify="right")
    for i in _shown_states(model):
        t.add_row(model.states()[i], *[f"{res.trace[k, i]:.4f}" for k in cols_k])
    return t


def solve_main(argv: list[str], prog: str) -> int:
    from rlfoundations.runs import output_file

    settings = tyro.cli(SolveSettings, args=argv, prog=prog)
    if settings.plot is not None:
        output_file(settings.plot, "--plot")
    model, res = _solve(settings)
    if settings.json:
        sys.stdout.write(_as_json(model, res, settings) + "\n")
    else:
        _print_human(model, res, settings)
    if settings.plot:
        from rlfoundations.plots import value_plot

        arrows = ["·" if model.terminal[i] else _policy_text(model, row)
                  for i, row in enumerate(res.policy)]
        path = value_plot(res.V, settings.plot, f"{model.name}: {res.method}", model.grid,
                          arrows, res.trace if settings.show_trace else None, model.states())
        print(f"plot written to {path}", file=sys.stderr)
    return 0
