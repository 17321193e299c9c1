"""The diagnostics behind budgets-3.txt: TD control runs watched from inside (hooks that only
read), 20 runs by default.

    python nstep_diag.py along MDP ALGO RUNS '{"n": 2, "alpha": 0.1, "checks": 10}'
    python nstep_diag.py first MDP ALGO RUNS '{"n": 2, "episodes": 600}'
    python nstep_diag.py qpi MDP EPISODES ALPHA

``along``: at each check, over the runs, the fraction within 1% of V*, the median regret,
mean Q - Q* over the reachable pairs, and on the greedy policy's path (discounted occupancy
from the start > 1e-3) the states whose greedy action is not optimal: how many, their
occupancy, the behaviour's probability of an optimal action there and the gap
Q(s, greedy) - max Q(s, a*). ``first``: each pair's first update, its target against Q*(s,a)
and how far it moved Q(s,a) down. ``qpi``: n-step SARSA under a fixed uniform behaviour
against the exact Q^pi (n = 1, 2, 4). Settings: SARSA's preset for the MDP (the JSON given
overrides it).
"""

from __future__ import annotations

import json
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from rlfoundations.mdp.examples import make  # noqa: E402
from rlfoundations.td import Schedule, learn_q  # noqa: E402
from rlfoundations.td.control import ControlSettings, _Control  # noqa: E402
from rlfoundations.td.exact import _dense  # noqa: E402
from rlfoundations.td.presets import _parsed, preset_for  # noqa: E402


class Along(_Control):
    def __init__(self, mdp, s):
        super().__init__(mdp, s)
        self.stats: dict[int, list[dict[str, float]]] = {}

    def _evaluate(self, runs):
        k = self.episode[runs]
        hit = self.is_eval[k]
        super()._evaluate(runs)
        mdp, S = self.mdp, self.mdp.S
        V = np.where(mdp.q_mask, self.Q_star, -np.inf).max(1)
        V = np.where(np.isfinite(V), V, 0.0)
        best = np.isclose(self.Q_star, V[:, None], atol=1e-6) & mdp.q_mask
        for r, kk in zip(runs[hit], k[hit], strict=True):
            q = self._table()[r] / (2 if self.Q2 is not None else 1)
            g = q.argmax(1)
            P = _dense(mdp)[np.arange(S), g].copy()
            P[self.sampler.ends] = 0
            occ = np.linalg.solve((np.eye(S) - mdp.gamma * P).T, self.start)
            wrong = np.flatnonzero((self.Q_star[np.arange(S), g] < V - 1e-6)
                                   & ~self.sampler.ends & (occ > 1e-3))
            pi = self.behaviour.probs(q, mdp.q_mask, np.full(S, kk))
            p_opt = (pi * best).sum(1)
            gaps = [q[x, g[x]] - q[x][best[x]].max() for x in wrong]
            self.stats.setdefault(int(kk), []).append({
                "q_err": float((q - self.Q_star)[self.measured].mean()),
                "wrong": len(wrong), "occ": float(occ[wrong].sum()),
                "p_opt": float(np.median(p_opt[wrong])) if len(wrong) else np.nan,
                "gap": float(np.median(gaps)) if gaps else np.nan})


class First(_Control):
    def __init__(self, mdp, s):
        super().__init__(mdp, s)
        self.seen = np.zeros(self.Q.shape, dtype=bool)
        self.targets: list[np.ndarray] = []
        self.drops: list[np.ndarray] = []

    def _move(self, Q, state, a, target, live, visits=None):
        n, st, at = self.runs[live], state[live], a[live]
        new = ~self.seen[n, st, at]
        self.targets.append(target[live][new] - self.Q_star[st[new], at[new]])
        before = Q[n, st, at].copy()
        super()._move(Q, state, a, target, live, visits)
        self.drops.append((before - Q[n, st, at])[new])
        self.seen[n, st, at] = True


def settings(mdp, algo: str, runs: int, given: dict) -> ControlSettings:
    checks = int(given.pop("checks", 10))
    values = {**preset_for(mdp, "sarsa"), **_parsed(given, "argv")}
    s = ControlSettings(**{**ControlSettings().__dict__, **values, "algo": algo, "runs": runs})
    s.eval_every = max(1, s.episodes // checks)
    s.check()
    return s


def along(name: str, algo: str, runs: int, given: dict) -> None:
    mdp = make(name)
    s = settings(mdp, algo, runs, given)
    t0 = time.process_time()
    c = Along(mdp, s)
    res = c.run()
    regret = (res.V_star_start - res.greedy_value) / abs(res.V_star_start)
    print(f"{name} {algo} {given} runs {runs} cpu {time.process_time() - t0:.0f}s")
    for j, e in enumerate(res.eval_episodes):
        st = c.stats.get(int(e), [])

        def med(key, st=st):
            return np.nanmedian([x[key] for x in st]) if st else np.nan
        print(f"  {e:6d} within {np.mean(regret[:, j] <= 0.01):.2f} "
              f"med {100 * np.nanmedian(regret[:, j]):7.2f}%  Q-Q* {med('q_err'):6.2f}  "
              f"wrong {med('wrong'):4.1f} occ {med('occ'):6.2f} p_opt {med('p_opt'):.2g} "
              f"gap {med('gap'):.3f}", flush=True)


def first(name: str, algo: str, runs: int, given: dict) -> None:
    mdp = make(name)
    c = First(mdp, settings(mdp, algo, runs, given))
    c.run()
    t, d = np.concatenate(c.targets), np.concatenate(c.drops)
    print(f"{given}: pairs {len(t)}, first target below Q* {(t < 0).mean():.2f}, median "
          f"target - Q* {np.median(t):.2f}; first drop median {np.median(d):.2f}, "
          f"> 2: {(d > 2).mean():.2f}, > 5: {(d > 5).mean():.2f}")


def qpi(name: str, episodes: int, alpha: float) -> None:
    mdp = make(name)
    S, g, avail = mdp.S, mdp.gamma, mdp.q_mask
    ends = mdp.terminal | mdp.absorbing
    P = _dense(mdp)
    pi = avail / avail.sum(1, keepdims=True)
    R = np.where(avail, mdp.R, 0.0)
    P_pi = np.einsum("sa,sat->st", pi, P)
    P_pi[ends] = 0
    V = np.linalg.solve(np.eye(S) - g * P_pi, np.where(ends, 0.0, (pi * R).sum(1)))
    Q_pi = R + g * P @ V
    Q_pi[ends] = 0
    m = avail & ~ends[:, None]
    for n in (1, 2, 4):
        res = learn_q(mdp, preset="none", algo="n-step-sarsa", n=n, runs=50, episodes=episodes,
                      alpha=alpha, omega=0.6, epsilon=Schedule(1.0), seed=1)
        err = (res.Q.mean(0) - Q_pi)[m]
        rms = np.sqrt(((res.Q - Q_pi)[:, m] ** 2).mean())
        print(f"n {n}: mean(Q - Q^pi) {err.mean():.4f}, max |mean Q - Q^pi| "
              f"{np.abs(err).max():.4f}, RMS over runs {rms:.4f}")


if __name__ == "__main__":
    what, *rest = sys.argv[1:]
    if what == "qpi":
        qpi(rest[0], int(rest[1]), float(rest[2]))
    else:
        {"along": along, "first": first}[what](rest[0], rest[1], int(rest[2]),
                                               json.loads(rest[3]) if len(rest) > 3 else {})
