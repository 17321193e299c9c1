"""Returns and advantages, from a batch of shape (T, N) (time by envs).

Lesson 71.5: G_t = sum_{k=0}^{T-1-t} gamma^k r_{t+k}, within one episode of T steps. With a learned
baseline V(s), the advantage estimate is A_t = G_t - V(s_t); generalised advantage
estimation (Schulman et al. 2016) interpolates between that and the TD residual:

    delta_t = r_t + gamma V(s_{t+1}) (1 - terminated_t) - V(s_t)
    A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1}

lambda = 1 gives the Monte Carlo return minus V; lambda = 0 gives delta_t (TD(0)).

Termination vs truncation: a terminated episode's future is worth 0; a truncated one (time
limit, or the end of a rollout) is worth V(s_{t+1}) and bootstraps from it. ``next_values``
holds V(obs[t+1]), which after a done step is the episode's final observation (Gymnasium's
next-step autoreset, see ``rlfoundations.rollout``).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.signal import lfilter


def discounted_cumsum(x: np.ndarray, gamma: float) -> np.ndarray:
    """y_t = sum_{k>=0} gamma^k x_{t+k} along axis 0, in one linear filter (no Python loop).

    For a batch where each column holds one episode from t = 0 followed by zeros, this is
    G_t = sum_k gamma^k r_{t+k} for every step of every episode at once.
    """
    x = np.asarray(x, dtype=np.float64)
    return lfilter([1.0], [1.0, -float(gamma)], x[::-1], axis=0)[::-1]


def gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
        terminated: np.ndarray, truncated: np.ndarray, gamma: float,
        gae_lambda: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE(gamma, lambda) advantages and the value targets A_t + V(s_t); all (T, N).

    ``values``: V(s_t); ``next_values``: V(s_{t+1}) (the final observation after a done
    step). The last step of the batch, if not done, bootstraps with V(s_T).
    """
    if not 0.0 <= gae_lambda <= 1.0:
        raise ValueError(f"gae_lambda must be in [0, 1], got {gae_lambda}")
    not_term = 1.0 - terminated.astype(np.float64)
    not_done = 1.0 - (terminated | truncated).astype(np.float64)
    deltas = rewards + gamma * next_values * not_term - values
    advantages = np.zeros(rewards.shape, dtype=np.float64)
    a = np.zeros(rewards.shape[1:], dtype=np.float64)
    coef = gamma * gae_lambda
    for t in range(rewards.shape[0] - 1, -1, -1):
        a = deltas[t] + coef * not_done[t] * a
        advantages[t] = a
    return advantages, advantages + values


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(x - mean) / (std + eps), the lesson's formula for returns (and PPO's for advantages).

    std is torch's unbiased (n - 1) estimate, as in the lesson, so one episode gives the
    lesson's numbers exactly; with fewer than two entries only the mean is removed.
    """
    if x.numel() < 2:
        return x - x.mean() if x.numel() else x
    return (x - x.mean()) / (x.std() + eps)
