"""TD prediction: V^pi of a given policy learned from its episodes, N runs at once.

The policy is fixed, so the episodes do not depend on what is learned: each round samples
one episode per run (arrays (N, T) padded past each run's end), and the algorithm then
moves V along it, step by step in the order the online algorithm would:

    mc          V(s_t) <- V(s_t) + alpha [G_t - V(s_t)],   G_t = sum_k gamma^k r_{t+k}
                (every visit, or the first visit of s_t in the episode), after the episode
    td0         V(s_t) <- V(s_t) + alpha [r_t + gamma V(s_{t+1}) - V(s_t)]
    n-step-td   V(s_t) <- V(s_t) + alpha [G_{t:t+n} - V(s_t)],
                G_{t:t+n} = sum_{k<n} gamma^k r_{t+k} + gamma^n V(s_{t+n})   (no bootstrap
                past the episode's end)
    td-lambda   online TD(lambda) with eligibility traces (Sutton and Barto, sec. 12.2):
                delta_t = r_t + gamma V(s_{t+1}) - V(s_t),   e <- gamma lambda e,
                e(s_t) <- e(s_t) + 1 (accumulating) or 1 (replacing),   V <- V + alpha delta e

V(s') = 0 at a terminal s'; an episode cut by ``max_episode_steps`` bootstraps from V(s').
The error after every episode is measured against the exact V^pi of the solvers: the root
mean square over the non-terminal states, per run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from rlfoundations.mdp.model import TabularMDP
from rlfoundations.mdp.solvers import policy_evaluation
from rlfoundations.td.sampling import Sampler

PredictionAlgo = Literal["mc", "td0", "n-step-td", "td-lambda"]
PREDICTION_ALGOS: tuple[str, ...] = get_args(PredictionAlgo)


@dataclass
class PredictionResult:
    """V (runs, S) at the end; ``rms`` (runs, episodes) after each episode against
    ``V_pi`` (S,), the exact value of the policy."""

    V: np.ndarray
    V_pi: np.ndarray
    rms: np.ndarray


@dataclass
class Episodes:
    """One episode per run, padded: states (N, T+1), rewards (N, T), ``length`` (N,) and
    whether each ended by termination (no bootstrap) or was cut (``terminated`` False)."""

    states: np.ndarray
    rewards: np.ndarray
    length: np.ndarray
    terminated: np.ndarray


def sample_episodes(sampler: Sampler, policy: np.ndarray) -> Episodes:
    """One episode in every run of ``sampler`` under ``policy`` (S, A)."""
    N = sampler.runs
    sampler.reset(np.ones(N, dtype=bool))
    cdf = np.cumsum(policy, axis=1)
    cdf /= cdf[:, -1:]
    states, rewards = [sampler.state.copy()], []
    alive = np.ones(N, dtype=bool)
    length = np.zeros(N, dtype=np.int64)
    terminated = np.zeros(N, dtype=bool)
    while alive.any():
        s = sampler.state
        a = np.minimum((cdf[s] <= sampler.rng.random(N)[:, None]).sum(1), policy.shape[1] - 1)
        nxt, r, term, trunc = sampler.step(a)
        rewards.append(np.where(alive, r, 0.0))
        states.append(np.where(alive, nxt, s))
        length += alive
        terminated |= alive & term
        alive &= ~(term | trunc)
        sampler.state = np.where(alive, nxt, s)  # finished runs stay where they ended
    return Episodes(np.stack(states, 1), np.stack(rewards, 1), length, terminated)


def predict_v(mdp: TabularMDP, policy: np.ndarray, algo: PredictionAlgo = "td0", *,
              runs: int = 100, episodes: int = 100, alpha: float | np.ndarray = 0.1,
              n: int = 1,
              lam: float = 0.9, traces: Literal["accumulating", "replacing"] = "accumulating",
              first_visit: bool = False, v_init: float = 0.0, seed: int = 0,
              max_episode_steps: int = 10_000) -> PredictionResult:
    """``runs`` independent runs of ``algo`` learning V^pi of ``policy`` (S, A) on ``mdp``,
    ``episodes`` episodes each; the RMS error against the exact V^pi after each.

    ``alpha`` may be an array (runs,): one step size per run, so that a sweep over step
    sizes is one call."""
    if algo not in PREDICTION_ALGOS:
        raise ValueError(f"unknown TD prediction algorithm {algo!r}; choose one of "
                         f"{', '.join(PREDICTION_ALGOS)}")
    alpha = np.broadcast_to(np.asarray(alpha, dtype=np.float64), (runs,))
    if not (np.isfinite(alpha).all() and (alpha > 0).all()):
        raise ValueError(f"alpha must be > 0, got {alpha.min()}")
    if n < 1 or episodes < 1:
        raise ValueError(f"n and episodes must be >= 1, got n={n}, episodes={episodes}")
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lambda must be in [0, 1], got {lam}")
    if traces not in ("accumulating", "replacing"):
        raise ValueError(f"traces must be accumulating or replacing, got {traces!r}")
    pi = mdp.check_policy(policy)
    rng = np.random.default_rng(seed)
    sampler = Sampler(mdp, runs, rng, max_episode_steps)
    V_pi = policy_evaluation(mdp, pi).V
    ends = sampler.ends
    V = np.where(ends, 0.0, v_init) * np.ones((runs, 1))
    rms = np.zeros((runs, episodes))
    update = {"mc": lambda e: _mc(V, e, mdp.gamma, alpha, first_visit),
              "td0": lambda e: _n_step(V, e, mdp.gamma, alpha, 1),
              "n-step-td": lambda e: _n_step(V, e, mdp.gamma, alpha, n),
              "td-lambda": lambda e: _td_lambda(V, e, mdp.gamma, alpha, lam, traces, ends)}[algo]
    with np.errstate(over="ignore", invalid="ignore"):  # a step size that diverges: inf
        for k in range(episodes):
            update(sample_episodes(sampler, pi))
            rms[:, k] = np.sqrt(np.mean((V[:, ~ends] - V_pi[~ends]) ** 2, axis=1))
    return PredictionResult(V, V_pi, rms)


def _mc(V: np.ndarray, e: Episodes, gamma: float, alpha: np.ndarray,
        first_visit: bool) -> None:
    N, T = e.rewards.shape
    runs = np.arange(N)
    G = _returns_to_end(e, V, gamma)  # G_t, bootstrapped from V(s_T) where cut
    seen = np.zeros(V.shape, dtype=bool)
    for t in range(T):
        s = e.states[:, t]
        live = t < e.length
        if first_visit:
            live &= ~seen[runs, s]
            seen[runs, s] = True
        V[runs[live], s[live]] += alpha[live] * (G[live, t] - V[runs[live], s[live]])


def _returns_to_end(e: Episodes, V: np.ndarray, gamma: float) -> np.ndarray:
    """D (N, T+1): D_t = sum_{k>=t} gamma^(k-t) r_k to the episode's end (bootstrapped
    from V(s_T) where the episode was cut), 0 past the end."""
    N, T = e.rewards.shape
    runs = np.arange(N)
    D = np.zeros((N, T + 1))
    acc = np.where(e.terminated, 0.0, V[runs, e.states[runs, e.length]])
    D[runs, e.length] = acc
    for t in range(T - 1, -1, -1):
        acc = np.where(t < e.length, e.rewards[:, t] + gamma * acc, acc)
        D[:, t] = np.where(t < e.length, acc, D[:, t])
    return D


def _n_step(V: np.ndarray, e: Episodes, gamma: float, alpha: np.ndarray, n: int) -> None:
    """For tau = 0, 1, ...: V(s_tau) toward G_{tau:tau+n}; in tau order, each with V as
    the earlier updates left it, which is the order of the online algorithm.

    G_{tau:tau+n} = D_tau - gamma^n D_{tau+n} + gamma^n V(s_{tau+n}) inside the episode,
    D_tau past it, with D the rewards' discounted sums to the end (``_returns_to_end``)."""
    N, T = e.rewards.shape
    runs = np.arange(N)
    D = _returns_to_end(e, np.zeros_like(V), gamma)  # rewards only: no bootstrap in D
    g_n = gamma ** n
    for tau in range(T):
        live = tau < e.length
        if not live.any():
            break
        inside = tau + n < e.length
        j = min(tau + n, T)
        G = np.where(inside, D[:, tau] - g_n * D[:, j] + g_n * V[runs, e.states[:, j]],
                     D[:, tau])
        cut = ~inside & ~e.terminated  # a cut episode bootstraps from V(s_T) at its end
        if cut.any():
            G = np.where(cut, G + gamma ** np.maximum(e.length - tau, 0)
                         * V[runs, e.states[runs, e.length]], G)
        s = e.states[:, tau]
        V[runs[live], s[live]] += alpha[live] * (G[live] - V[runs[live], s[live]])


def _td_lambda(V: np.ndarray, e: Episodes, gamma: float, alpha: np.ndarray, lam: float,
               traces: str, ends: np.ndarray) -> None:
    N, T = e.rewards.shape
    runs = np.arange(N)
    z = np.zeros_like(V)
    for t in range(T):
        live = t < e.length
        if not live.any():
            break
        s, s2 = e.states[:, t], e.states[:, t + 1]
        last = t + 1 == e.length
        v2 = np.where(last & e.terminated, 0.0, V[runs, s2])
        delta = np.where(live, e.rewards[:, t] + gamma * v2 - V[runs, s], 0.0)
        z *= gamma * lam
        if traces == "accumulating":
            z[runs[live], s[live]] += 1.0
        else:
            z[runs[live], s[live]] = 1.0
        V += (alpha * delta)[:, None] * z
        V[:, ends] = 0.0
