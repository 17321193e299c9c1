"""Tabular TD learning: N runs stepped together against a plain per-step Python loop, and
the episodes each control algorithm's preset needs on FrozenLake 8x8 and Taxi.

    python benchmarks/td.py speed [--runs 1000] [--episodes 500] [--loop-runs 20]
                                  [--repeats 3]
    python benchmarks/td.py budgets [--runs 100] [--mdps frozenlake8x8 taxi]
                                    [--algos sarsa ...] [--checks 20] [--seed 0]
                                    [--set KEY=VALUE ...]
    python benchmarks/td.py eps-bias [--mdps frozenlake8x8 taxi] [--eps 0.3 0.1 0.05]

``speed``: Q-learning on CliffWalking (epsilon 0.1, alpha 0.5, gamma 1), 1,000 runs of 500
episodes each through ``rlfoundations.td.learn_q``, against the loop that Gymnasium's
tutorials and most course code write (one run at a time, ``env.step`` and one Q-table
update per step), timed on ``--loop-runs`` runs and scaled to the same number of runs (the
runs are independent, so the loop's time is linear in them). CPU time of this process
(numpy is single-threaded at these sizes), medians over ``--repeats``; the two alternate.

``budgets``: every control algorithm with its built-in preset (``rlfoundations/presets/
td.json``, gamma 0.99 as the built-in MDPs have it) for the preset's budget of episodes,
``--runs`` runs; the exact value of each run's greedy policy at the start is checked
``--checks`` times along the budget. Printed per algorithm: the fraction of runs within 1%
of V* at the budget, the first check at which at least 95% were, and the median regret in
percent of V*. soft-q's greedy policy is compared with the hard V* as the others'.
``--set KEY=VALUE`` overrides a preset setting (a number, a schedule such as
``linear:1.0:0.1:10000``, or the behaviour's name), so a candidate preset is checked the same
way before it goes into ``td.json``; the row prints what was set.

``eps-bias``: exact, no sampling: the fixed point that Expected SARSA reaches at a constant
epsilon, Q = R + gamma P sum_a' pi_eps(a'|s') Q(s', a') with pi_eps epsilon-greedy around
argmax Q itself (iterated to 1e-12), and how far its greedy policy's value at the start is
short of V*: the lowest floor of epsilon an on-policy learner may keep and still be judged
within 1%.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

# one BLAS thread: the exact evaluations (batched dense solves, S = 501 on Taxi) spin
# threads that waste ten times the CPU time on a shared machine
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def vectorized(runs: int, episodes: int, seed: int) -> float:
    from rlfoundations.mdp.examples import from_gymnasium
    from rlfoundations.td import Schedule, learn_q

    mdp = from_gymnasium("CliffWalking-v1", 1.0)
    t0 = time.process_time()
    res = learn_q(mdp, algo="q-learning", runs=runs, episodes=episodes, alpha=0.5,
                  epsilon=Schedule(0.1), seed=seed)
    seconds = time.process_time() - t0
    assert np.isfinite(res.returns).all()
    return seconds


def plain_loop(runs: int, episodes: int, seed: int) -> float:
    """Q-learning as a tutorial writes it: a Python loop over steps of one Gymnasium env."""
    import gymnasium as gym

    env = gym.make("CliffWalking-v1")
    n_s, n_a = env.observation_space.n, env.action_space.n
    rng = np.random.default_rng(seed)
    t0 = time.process_time()
    for run in range(runs):
        Q = np.zeros((n_s, n_a))
        for episode in range(episodes):
            s, _ = env.reset(seed=seed * 1_000_003 + run * 1009 + episode)
            done = False
            while not done:
                if rng.random() < 0.1:
                    a = int(rng.integers(n_a))
                else:
                    best = np.flatnonzero(Q[s] == Q[s].max())
                    a = int(best[rng.integers(len(best))])
                s2, r, terminated, truncated, _ = env.step(a)
                target = r + (0.0 if terminated else Q[s2].max())
                Q[s, a] += 0.5 * (target - Q[s, a])
                s, done = s2, terminated or truncated
    return time.process_time() - t0


def speed(args) -> None:
    vec, loop = [], []
    for k in range(args.repeats):
        vec.append(vectorized(args.runs, args.episodes, k))
        loop.append(plain_loop(args.loop_runs, args.episodes, k) * args.runs / args.loop_runs)
        print(f"repeat {k}: vectorized {vec[-1]:.2f} s, loop {loop[-1]:.1f} s "
              f"(scaled from {args.loop_runs} runs)", flush=True)
    v, lp = statistics.median(vec), statistics.median(loop)
    print(f"\n| Q-learning, CliffWalking, {args.runs} runs x {args.episodes} episodes | CPU s |")
    print("|---|---|")
    print(f"| rlfoundations.td.learn_q (N runs as arrays) | {v:.2f} |")
    print(f"| plain per-step loop (Gymnasium env, scaled from {args.loop_runs} runs) | "
          f"{lp:.1f} |")
    print(f"| ratio | {lp / v:.0f}x |")


def budgets(args) -> None:
    from rlfoundations.mdp.examples import make
    from rlfoundations.td import CONTROL_ALGOS, learn_q
    from rlfoundations.td.presets import check_settings, preset_for

    rows = []
    given = _overrides(args.set)
    for name in args.mdps:
        mdp = make(name)
        for algo in args.algos or CONTROL_ALGOS:
            over = check_settings(given, "--set", algo)
            budget = int(over.get("episodes", preset_for(mdp, algo).get("episodes", 0)))
            if not budget:
                print(f"{name} {algo}: no preset", flush=True)
                continue
            t0 = time.process_time()
            res = learn_q(mdp, **{**over, "algo": algo, "runs": args.runs, "seed": args.seed,
                                  "eval_every": max(1, budget // args.checks)})
            seconds = time.process_time() - t0
            regret = (res.V_star_start - res.greedy_value) / abs(res.V_star_start)
            within = (regret <= 0.01).mean(axis=0)  # a NaN value (never ends) is not within
            met = np.flatnonzero(within >= 0.95)
            first = str(res.eval_episodes[met[0]]) if len(met) else "missed"
            row = (f"| {name} | {algo} | {budget} | {within[-1]:.2f} | {first} | "
                   f"{100 * np.nanmedian(regret[:, -1]):.2f} | {seconds:.0f} |")
            if given:
                row += " set " + " ".join(f"{k}={v}" for k, v in given.items()) + " |"
            rows.append(row)
            print(row, flush=True)
            print("    within 1% at each check: " + " ".join(
                f"{e}:{w:.2f}" for e, w in zip(res.eval_episodes, within, strict=True)),
                flush=True)
    print(f"\n{args.runs} runs, gamma 0.99; within: V*(start) - V^greedy(start) <= 1% of V*")
    print("| MDP | algorithm | budget (episodes) | within 1% at the budget | first check "
          ">= 95% | median regret % | CPU s |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))


def _overrides(pairs: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` pairs as preset settings: integers, numbers, else the text (a schedule
    or a behaviour's name)."""
    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set {pair!r}: expected KEY=VALUE")
        value: object = text
        for kind in (int, float):
            try:
                value = kind(text)
                break
            except ValueError:
                pass
        if key in ("alpha", "omega", "q_init") and isinstance(value, int):
            value = float(value)
        out[key] = value
    return out


def eps_bias(args) -> None:
    from rlfoundations.mdp.examples import make
    from rlfoundations.td.exact import greedy_values, optimal_q

    for name in args.mdps:
        mdp = make(name)
        _, v_star = optimal_q(mdp)
        avail = mdp.q_mask
        ends = mdp.terminal | mdp.absorbing
        start = mdp.initial * ~ends
        start = start / start.sum()
        R = np.where(avail, mdp.R, 0.0)
        for eps in args.eps:
            Q = np.where(avail, 0.0, -np.inf)
            for _ in range(100_000):
                best = Q == Q.max(1, keepdims=True)
                pi = ((1 - eps) * best / best.sum(1, keepdims=True)
                      + eps * avail / avail.sum(1, keepdims=True))
                V = np.where(ends, 0.0, (pi * np.where(avail, Q, 0.0)).sum(1))
                new = np.where(avail, R + mdp.gamma * (mdp.P @ V).reshape(mdp.S, mdp.A),
                               -np.inf)
                gap = np.abs(np.where(avail, new - Q, 0.0)).max()
                Q = new
                if gap < 1e-12:
                    break
            v = greedy_values(mdp, Q.argmax(1)[None])[0] @ start
            print(f"| {name} | {eps:g} | {100 * (v_star - v) / abs(v_star):.3f} |", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    sp = sub.add_parser("speed", help="vectorized runs against the tutorial's loop")
    sp.add_argument("--runs", type=int, default=1000)
    sp.add_argument("--episodes", type=int, default=500)
    sp.add_argument("--loop-runs", type=int, default=20)
    sp.add_argument("--repeats", type=int, default=3)
    bp = sub.add_parser("budgets", help="each control algorithm's preset budget, 100 runs")
    bp.add_argument("--runs", type=int, default=100)
    bp.add_argument("--mdps", nargs="+", default=["frozenlake8x8", "taxi"])
    bp.add_argument("--algos", nargs="+", default=None)
    bp.add_argument("--checks", type=int, default=20)
    bp.add_argument("--seed", type=int, default=0)
    bp.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="override a preset setting (e.g. alpha=0.1 temperature=0.5)")
    ep = sub.add_parser("eps-bias", help="exact: the greedy policy of Expected SARSA's "
                        "fixed point at a constant epsilon, against V*")
    ep.add_argument("--mdps", nargs="+", default=["frozenlake8x8", "taxi"])
    ep.add_argument("--eps", nargs="+", type=float, default=[0.7, 0.5, 0.3, 0.2, 0.1, 0.05])
    args = p.parse_args()
    {"speed": speed, "budgets": budgets, "eps-bias": eps_bias}[args.what](args)


if __name__ == "__main__":
    main()
