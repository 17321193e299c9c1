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

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch only for the annotation: this module is shared with the tabular side
    import torch


def discounted_cumsum(x: np.ndarray, discount: float,
                      done: np.ndarray | None = None) -> np.ndarray:
    """y_t = x_t + discount (1 - done_t) y_{t+1} along axis 0 (time), y_T = 0; shape kept.

    The one discounted sum of the package: with x = r and discount = gamma it is the lesson's
    return G_t = sum_{k>=0} gamma^k r_{t+k} within each episode (``done`` marks an
    episode's last step, so the sum restarts there); with x = delta and discount =
    gamma lambda it is GAE (:func:`gae`). The loop exactly as written, backwards over t and
    vectorized over the other axes (envs).
    """
    x = np.asarray(x, dtype=np.float64)
    carry = np.ones(x.shape) if done is None else 1.0 - np.asarray(done, dtype=np.float64)
    y = np.zeros(x.shape, dtype=np.float64)
    acc = np.zeros(x.shape[1:], dtype=np.float64)
    for t in range(x.shape[0] - 1, -1, -1):
        acc = x[t] + discount * carry[t] * acc
        y[t] = acc
    return y


def gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
        terminated: np.ndarray, truncated: np.ndarray, gamma: float,
        gae_lambda: float, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """GAE(gamma, lambda) advantages and the value targets A_t + V(s_t); all (T, N).

        delta_t = r_t + gamma V(s_{t+1}) (1 - terminated_t) - V(s_t)
        A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},   done = terminated | truncated

    ``values``: V(s_t); ``next_values``: V(s_{t+1}) (the final observation after a done
    step). The last step of the batch, if not done, bootstraps with V(s_T). ``valid``
    (T, N): steps outside any episode (autoreset steps, padding) get delta = 0. With
    lambda = 1 and V = 0 the advantage is the lesson's return G_t (REINFORCE).
    """
    not_term = 1.0 - np.asarray(terminated, dtype=np.float64)
    done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
    deltas = rewards + gamma * next_values * not_term - values
    if valid is not None:
        deltas = np.where(valid, deltas, 0.0)
    advantages = discounted_cumsum(deltas, gamma * gae_lambda, done)
    return advantages, advantages + values


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(x - mean) / (std + eps), the lesson's formula for returns (and PPO's for advantages).

    std is torch's unbiased (n - 1) estimate, as in the lesson, so one episode gives the
    lesson's numbers exactly; with fewer than two entries only the mean is removed.
    """
    if x.numel() < 2:
        return x - x.mean() if x.numel() else x
    return (x - x.mean()) / (x.std() + eps)
