"""Policies from action values (lesson section 71.2), as (S, A) arrays pi(a|s).

    Deterministic:  pi(s) = argmax_a Q(s,a)                  greedy_policy
    Stochastic:     pi(a|s) = softmax(Q(s,a) / temperature)   softmax_policy
    epsilon-greedy: pi(a|s) = (1 - eps) [a = argmax] + eps / |A(s)|

An unavailable action is given either by ``mask`` (S, A) (True = available) or by
Q(s,a) = -inf, as the solvers return it; such an action never gets probability.
"""

from __future__ import annotations

import numpy as np


def _prepare(Q: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    Q = np.asarray(Q, dtype=np.float64)
    if Q.ndim != 2 or 0 in Q.shape:
        raise ValueError(f"Q must have shape (S, A) with S, A >= 1; got {Q.shape}")
    if mask is None:
        mask = Q > -np.inf
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != Q.shape:
            raise ValueError(f"mask must have the shape of Q {Q.shape}; got {mask.shape}")
        mask = mask & (Q > -np.inf)
    if np.isnan(Q).any():
        s, a = np.argwhere(np.isnan(Q))[0]
        raise ValueError(f"Q(s={s}, a={a}) is NaN")
    empty = ~mask.any(axis=1)
    if empty.any():
        raise ValueError(f"state s={int(np.flatnonzero(empty)[0])} has no available action")
    return np.where(mask, Q, -np.inf), mask


def uniform_policy(mask: np.ndarray) -> np.ndarray:
    """pi(a|s) = 1/|A(s)| over the available actions A(s); ``mask`` is (S, A) bool.

    A row without an available action (a terminal state) gets 1/A everywhere.
    """
    m = np.asarray(mask, dtype=np.float64)
    counts = m.sum(axis=1, keepdims=True)
    return np.where(counts > 0, m / np.maximum(counts, 1), 1.0 / m.shape[1])


def greedy_policy(Q: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """pi(s) = argmax_a Q(s,a) as a one-hot (S, A) array.

    Ties go to the lowest action index (numpy's argmax). Unavailable actions (mask False,
    or Q = -inf) are never chosen.
    """
    Qm, _ = _prepare(Q, mask)
    pi = np.zeros_like(Qm)
    pi[np.arange(Qm.shape[0]), np.argmax(Qm, axis=1)] = 1.0
    return pi


def softmax_policy(Q: np.ndarray, temperature: float, mask: np.ndarray | None = None) -> np.ndarray:
    """pi(a|s) = exp(Q(s,a)/temperature) / sum_b exp(Q(s,b)/temperature), shape (S, A).

    Computed stably as exp((Q - max_b Q)/temperature). As temperature -> 0 it tends to the
    greedy policy (uniform over the maximizers when several tie); temperature -> inf gives
    the uniform policy over the available actions. temperature <= 0 is an error.
    """
    t = float(temperature)
    if not np.isfinite(t) or t <= 0:
        raise ValueError(f"temperature must be > 0 (finite), got {temperature!r}; for the limit "
                         "temperature -> 0 use greedy_policy")
    Qm, mask = _prepare(Q, mask)
    with np.errstate(over="ignore", invalid="ignore"):  # a gap overflowing to inf -> weight 0
        z = (Qm - Qm.max(axis=1, keepdims=True)) / t
        e = np.where(mask, np.exp(z), 0.0)
    return e / e.sum(axis=1, keepdims=True)


def epsilon_greedy_policy(Q: np.ndarray, eps: float, mask: np.ndarray | None = None) -> np.ndarray:
    """pi(a|s) = (1 - eps) [a = argmax_b Q(s,b)] + eps / |A(s)| for available a, (S, A).

    A(s) is the set of available actions; ties broken as in :func:`greedy_policy`.
    """
    e = float(eps)
    if not np.isfinite(e) or not 0.0 <= e <= 1.0:
        raise ValueError(f"eps must be in [0, 1], got {eps!r}")
    Qm, mask = _prepare(Q, mask)
    return (1.0 - e) * greedy_policy(Qm) + e * uniform_policy(mask)
