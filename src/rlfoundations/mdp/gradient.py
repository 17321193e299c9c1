"""The exact policy gradient of a tabular softmax policy, and sampled estimates of it.

This is where the two halves meet: on a ``TabularMDP`` the policy gradient theorem
(lesson 71.5) can be evaluated exactly, so the sampled REINFORCE estimators can be
checked against the truth (bias) and measured (variance).

Policy: pi_theta(a|s) = softmax(theta[s])_a, theta of shape (S, A) (unavailable actions
get probability 0). Objective: J(theta) = sum_s mu(s) V^pi(s), mu the initial
distribution. Policy gradient theorem:

    grad J = sum_s d^pi(s) sum_a grad pi(a|s) Q^pi(s,a),
    d^pi(s) = sum_t gamma^t Pr(s_t = s)   (d^pi = mu^T (I - gamma P_pi)^-1)

and for the softmax, d pi(a|s) / d theta[s,b] = pi(a|s) ([a = b] - pi(b|s)), so

    dJ / d theta[s,a] = d^pi(s) pi(a|s) A^pi(s,a).

Sampled (one episode tau): grad log pi(a_t|s_t) = e_{s_t} (onehot(a_t) - pi(.|s_t)), and

    g(tau) = sum_t gamma^t G_t grad log pi(a_t|s_t)   ("discounted": unbiased for grad J)
    g(tau) = sum_t         G_t grad log pi(a_t|s_t)   ("lesson": the lesson's REINFORCE,
                                                       biased for gamma < 1)
    g(tau) = sum_t gamma^t (G_t - V^pi(s_t)) grad log pi(a_t|s_t)
                                                      ("baseline": the exact V^pi as the
                                                       baseline: unbiased, less variance)
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from rlfoundations.advantages import discounted_cumsum

from .model import TabularMDP
from .solvers import policy_evaluation

WEIGHTINGS = ("discounted", "lesson", "baseline")


def softmax_from_logits(theta: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """pi(a|s) = exp(theta[s,a]) / sum_b exp(theta[s,b]) over available actions; (S, A)."""
    theta = np.asarray(theta, dtype=np.float64)
    logits = theta if mask is None else np.where(mask, theta, -np.inf)
    z = np.exp(logits - logits.max(1, keepdims=True))
    return z / z.sum(1, keepdims=True)


def _check_theta(mdp: TabularMDP, theta) -> np.ndarray:
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (mdp.S, mdp.A):
        raise ValueError(f"theta must have shape (S, A) = ({mdp.S}, {mdp.A}), "
                         f"got {theta.shape}")
    if not np.isfinite(theta).all():
        raise ValueError("theta must be finite")
    return theta


def discounted_visitation(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """d^pi(s) = sum_t gamma^t Pr(s_t = s | s_0 ~ mu): solves (I - gamma P_pi)^T d = mu."""
    P_pi = mdp.P_pi(policy)
    M = sp.identity(mdp.S, format="csc") - mdp.gamma * P_pi.T.tocsc()
    return np.asarray(spla.spsolve(M, mdp.initial), dtype=np.float64)


def exact_policy_gradient(mdp: TabularMDP, theta) -> tuple[float, np.ndarray]:
    """J(theta) and dJ/dtheta[s,a] = d^pi(s) pi(a|s) A^pi(s,a), shape (S, A)."""
    theta = _check_theta(mdp, theta)
    pi = softmax_from_logits(theta, mdp.action_mask)
    ev = policy_evaluation(mdp, pi, method="exact")
    d = discounted_visitation(mdp, pi)
    A = np.where(pi > 0, ev.Q - ev.V[:, None], 0.0)
    return float(mdp.initial @ ev.V), d[:, None] * pi * A


def _successor_sampler(mdp: TabularMDP):
    """Draw s' ~ P(.|s,a) for a batch of rows s*A + a at once, from the CSR arrays.

    Returns (s', ended): a row that sums to less than 1 (``missing_mass="terminates"``) ends
    the episode with the missing probability; a row that sums to 1 within round-off never
    does (its draw is rescaled by the row's sum)."""
    P = mdp.P  # (S*A, S) CSR, row s*A + a
    cum = np.cumsum(P.data)
    start = np.concatenate([[0.0], cum])[P.indptr[:-1]]
    total = np.concatenate([[0.0], cum])[P.indptr[1:]] - start
    scale = np.where(mdp.leaks, 1.0, total)  # leaking rows: draw u in [0, 1), end if u >= sum

    def sample(rows: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        u = rng.random(rows.shape) * scale[rows]
        ended = u >= total[rows]
        k = np.searchsorted(cum, start[rows] + u, side="right")
        k = np.minimum(np.maximum(k, P.indptr[rows]), np.maximum(P.indptr[rows + 1] - 1,
                                                                 P.indptr[rows]))
        return P.indices[np.minimum(k, len(P.indices) - 1)], ended

    return sample


def sampled_gradients(mdp: TabularMDP, theta, episodes: int, horizon: int,
                      weighting: str = "discounted", seed: int = 0) -> np.ndarray:
    """One REINFORCE estimate per episode, (episodes, S, A); all episodes simulated at once.

    Episodes start from mu, end at a terminal state or after ``horizon`` steps (for
    gamma < 1 the cut costs at most gamma^horizon max|R| / (1 - gamma)). Rewards are the
    model's expected rewards R(s,a).
    """
    theta = _check_theta(mdp, theta)
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {', '.join(WEIGHTINGS)}, got {weighting!r}")
    if episodes < 1 or horizon < 1:
        raise ValueError(f"episodes and horizon must be >= 1, got {episodes}, {horizon}")
    rng = np.random.default_rng(seed)
    pi = softmax_from_logits(theta, mdp.action_mask)
    cdf = np.cumsum(pi, 1)
    successor = _successor_sampler(mdp)
    K, A, gamma = episodes, mdp.A, mdp.gamma
    s = rng.choice(mdp.S, size=K, p=mdp.initial)
    alive = ~mdp.terminal[s]
    states = np.zeros((horizon, K), dtype=np.int64)
    actions = np.zeros((horizon, K), dtype=np.int64)
    rewards = np.zeros((horizon, K))
    valid = np.zeros((horizon, K), dtype=bool)
    for t in range(horizon):  # a loop over time; episodes and states are vectorized
        if not alive.any():
            horizon = t
            break
        a = (rng.random((K, 1)) > cdf[s]).sum(1)
        a = np.minimum(a, A - 1)
        states[t], actions[t], valid[t] = s, a, alive
        rewards[t] = np.where(alive, mdp.R[s, a], 0.0)
        nxt, ended = successor(s * A + a, rng)
        s = np.where(alive, nxt, s)
        alive = alive & ~mdp.terminal[s] & ~ended
    states, actions = states[:horizon], actions[:horizon]
    rewards, valid = rewards[:horizon], valid[:horizon]
    G = discounted_cumsum(rewards, gamma)  # each column: one episode from t = 0, then zeros
    if weighting == "baseline":
        G = G - policy_evaluation(mdp, pi, method="exact").V[states]
    w = G if weighting == "lesson" else G * (gamma ** np.arange(horizon))[:, None]
    w = np.where(valid, w, 0.0)
    grads = np.zeros((K, mdp.S, A))
    ep = np.broadcast_to(np.arange(K), states.shape)
    # g[k, s_t, :] += w_t (onehot(a_t) - pi(.|s_t)), all (t, k) at once
    np.add.at(grads, (ep, states, actions), w)
    np.add.at(grads, (ep, states), -w[..., None] * pi[states])
    return grads


def estimator_report(mdp: TabularMDP, theta, episodes: int = 4000, horizon: int | None = None,
                     seed: int = 0) -> dict[str, dict[str, float]]:
    """Each estimator against the exact gradient: bias, its standard error, variance, MSE.

    ``bias`` = ||mean_k g_k - grad J||; ``bias_se``: the norm of the bias one would see from
    sampling noise alone (sqrt(trace Cov / K)); ``total_variance`` = E||g - E g||^2;
    ``mse`` = E||g - grad J||^2 (one episode's squared error).
    """
    if horizon is None:
        horizon = 1000 if mdp.gamma == 1 else int(np.ceil(np.log(1e-8) / np.log(max(
            mdp.gamma, 1e-3))))
    J, exact = exact_policy_gradient(mdp, theta)
    report = {"_exact": {"J": J, "grad_norm": float(np.linalg.norm(exact)),
                         "episodes": episodes, "horizon": horizon}}
    for weighting in WEIGHTINGS:
        g = sampled_gradients(mdp, theta, episodes, horizon, weighting, seed).reshape(
            episodes, -1)
        mean = g.mean(0)
        var = float(((g - mean) ** 2).sum(1).mean())
        report[weighting] = {
            "bias": float(np.linalg.norm(mean - exact.ravel())),
            "bias_se": float(np.sqrt(var / episodes)),
            "total_variance": var,
            "mse": float(((g - exact.ravel()) ** 2).sum(1).mean())}
    return report
