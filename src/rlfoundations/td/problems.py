"""The textbook's sampled-learning problems (Sutton and Barto, 2nd edition, ch. 6, 7, 12).

    random_walk(5)        Example 6.2: states A..E between two terminals, start at C, +1 on
                          the right exit; V^pi of the random policy is 1/6 ... 5/6
    random_walk(19, -1)   Figure 7.2 and chapter 12: 19 states, -1 left, +1 right; V^pi
                          is -0.9 ... 0.9
    maximization_bias()   Figure 6.5: from A, right ends the episode (0); left goes to B
                          (0), whose many actions end it with reward N(-0.1, 1)

The walks move left or right with probability 1/2 under the uniform policy of two
deterministic actions, so every transition's reward is what the book's is.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from rlfoundations.mdp.model import TabularMDP


def random_walk(n: int = 5, left_reward: float = 0.0, right_reward: float = 1.0,
                gamma: float = 1.0) -> TabularMDP:
    """n states 1..n between terminals 0 and n+1, actions left and right, start in the
    middle; the exits pay ``left_reward`` and ``right_reward``."""
    if n < 1 or n % 2 == 0:
        raise ValueError(f"a random walk has an odd number of states >= 1, got {n}")
    S, A = n + 2, 2
    s = np.arange(S)
    nxt = np.stack([np.maximum(s - 1, 0), np.minimum(s + 1, S - 1)], axis=1)  # (S, A)
    P = sp.csr_matrix((np.ones(S * A), nxt.ravel(), np.arange(S * A + 1)), shape=(S * A, S))
    R = np.zeros((S, A))
    R[1, 0], R[n, 1] = left_reward, right_reward
    initial = np.zeros(S)
    initial[(n + 1) // 2] = 1.0
    letters = [chr(ord("A") + i) for i in range(n)] if n <= 26 else [str(i) for i in
                                                                      range(1, n + 1)]
    return TabularMDP(P, R, gamma, initial=initial, terminal=[0, S - 1],
                      state_names=["left end", *letters, "right end"],
                      action_names=["left", "right"], name=f"random-walk-{n}")


def random_policy(mdp: TabularMDP) -> np.ndarray:
    """pi(a|s) uniform over the available actions, (S, A)."""
    m = mdp.q_mask.astype(float)
    return m / m.sum(1, keepdims=True)


def maximization_bias(b_actions: int = 10, mean: float = -0.1,
                      std: float = 1.0) -> tuple[TabularMDP, np.ndarray]:
    """(mdp, reward_std) of Figure 6.5: states A (start), B and the terminal; from A, action
    0 (left) goes to B, action 1 (right) ends the episode, both with reward 0; each of B's
    ``b_actions`` ends it with reward N(mean, std^2) (``reward_std`` holds std there)."""
    S, A = 3, max(2, b_actions)
    rows, cols = [0 * A + 0, 0 * A + 1], [1, 2]
    for a in range(b_actions):
        rows.append(1 * A + a)
        cols.append(2)
    rows += [2 * A + a for a in range(A)]
    cols += [2] * A
    P = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(S * A, S))
    R = np.zeros((S, A))
    R[1, :b_actions] = mean
    mask = np.zeros((S, A), dtype=bool)
    mask[0, :2] = True
    mask[1, :b_actions] = True
    mask[2] = True
    reward_std = np.zeros((S, A))
    reward_std[1, :b_actions] = std
    mdp = TabularMDP(P, R, 1.0, initial=[1.0, 0.0, 0.0], terminal=[2], action_mask=mask,
                     state_names=["A", "B", "end"], name="maximization-bias")
    return mdp, reward_std
