"""The exact answers that sampled learners are measured against, from the model.

    optimal_q        Q* by value iteration (or the soft Q* of soft value iteration)
    greedy_values    V^pi of many deterministic policies at once, by a batched linear solve
                     (I - gamma P_pi) V = R_pi, one (S, S) system per policy
    soft_value_iteration
                     V(s) = tau log sum_a exp(Q(s,a) / tau),  Q = R + gamma P V

The soft Bellman equation's fixed point is the optimal value of the entropy-regularized
objective E[sum_t gamma^t (r_t + tau H(pi(.|s_t)))]; its optimal policy is exactly the
lesson's softmax(Q(s,a) / tau), and as tau -> 0 it recovers V* (0 <= V_tau - V* <=
tau log|A| / (1 - gamma)). SAC optimizes the same objective with networks on continuous
actions: its critic's target is this soft backup, its actor the softmax's continuous form.
"""

from __future__ import annotations

import numpy as np

from rlfoundations.mdp.model import TabularMDP
from rlfoundations.mdp.solvers import value_iteration

DENSE_MAX_S = 2_000  # greedy_values solves dense (S, S) systems


def optimal_q(mdp: TabularMDP, tau: float | None = None) -> tuple[np.ndarray, float]:
    """(Q*, V*(start)): Q* (S, A) with -inf at unavailable actions and 0 at terminal
    states, and V* averaged over the start distribution (terminal starts excluded). With
    ``tau``, the soft Q* and soft V* of :func:`soft_value_iteration`."""
    if tau is None:
        res = value_iteration(mdp, tol=1e-10)
        Q, V = res.Q.copy(), res.V
    else:
        V, Q = soft_value_iteration(mdp, tau)
    ends = mdp.terminal | mdp.absorbing
    Q[ends] = np.where(mdp.q_mask[ends], 0.0, -np.inf)
    start = np.where(ends, 0.0, mdp.initial)
    return Q, float(V @ (start / start.sum()))


def soft_max(q: np.ndarray, tau: float) -> np.ndarray:
    """V(s) = tau log sum_a exp(Q(s,a) / tau) for each row of ``q`` (R, A), over its finite
    entries (unavailable actions hold -inf), computed from the row's max; -inf for a row
    with none."""
    m = np.max(q, axis=1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(np.isfinite(q), np.exp((q - m) / tau), 0.0)
        return m[:, 0] + tau * np.log(z.sum(1))


def soft_value_iteration(mdp: TabularMDP, tau: float, tol: float = 1e-10,
                         max_iter: int = 1_000_000) -> tuple[np.ndarray, np.ndarray]:
    """(V_tau, Q_tau) of the soft Bellman equation

        Q(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) V(s'),   V(s) = tau log sum_a exp(Q(s,a)/tau)

    iterated to ||V_{k+1} - V_k||_inf <= tol (a gamma-contraction for gamma < 1, as the
    hard backup). Its optimal policy is softmax(Q_tau / tau) (``mdp.policies``)."""
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"temperature tau must be > 0, got {tau}")
    if mdp.gamma >= 1.0:
        raise ValueError("soft value iteration needs gamma < 1 (the entropy bonus of an "
                         "endless episode is unbounded)")
    S, A = mdp.S, mdp.A
    ends = mdp.terminal | mdp.absorbing
    V = np.zeros(S)
    P, R = mdp.P_eff, np.where(mdp.q_mask, mdp.R_eff, 0.0)
    for _ in range(max_iter):
        Q = R + mdp.gamma * (P @ V).reshape(S, A)
        V_new = soft_max(np.where(mdp.action_mask, Q, -np.inf), tau)
        V_new[ends] = 0.0
        if np.max(np.abs(V_new - V)) <= tol:
            V = V_new
            break
        V = V_new
    Q = R + mdp.gamma * (P @ V).reshape(S, A)
    return V, np.where(mdp.q_mask, Q, -np.inf)


def greedy_values(mdp: TabularMDP, actions: np.ndarray) -> np.ndarray:
    """V^pi (k, S) of k deterministic policies pi(s) = actions[i, s] (k, S), by the batched
    solve of (I - gamma P_pi) V = R_pi.

    gamma = 1: from a state where the policy ends the episode with probability < 1 the
    return has no finite expectation in general (an endless walk of costs); V is NaN there.
    """
    S = mdp.S
    if S > DENSE_MAX_S:
        raise ValueError(f"greedy_values solves dense systems: S = {S} > {DENSE_MAX_S}")
    actions = np.asarray(actions, dtype=np.int64)
    dense = _dense(mdp)  # (S, A, S)
    ends = mdp.terminal | mdp.absorbing
    rows = np.arange(S)
    P_pi = dense[rows, actions]  # (k, S, S)
    R_pi = mdp.R_eff[rows, actions]  # (k, S)
    P_pi[:, ends] = 0.0
    R_pi[:, ends] = 0.0
    stuck = _never_ends(P_pi, ends) if mdp.gamma >= 1.0 else np.zeros(R_pi.shape, bool)
    if stuck.any():  # take those states out of the system: V = NaN there
        P_pi = np.where(stuck[:, :, None] | stuck[:, None, :], 0.0, P_pi)
        R_pi = np.where(stuck, 0.0, R_pi)
    M = np.eye(S)[None] - mdp.gamma * P_pi
    V = np.linalg.solve(M, R_pi[..., None])[..., 0]
    return np.where(stuck, np.nan, V)


def _dense(mdp: TabularMDP) -> np.ndarray:
    cached = getattr(mdp, "_td_dense", None)
    if cached is None:
        cached = mdp.P_eff.toarray().reshape(mdp.S, mdp.A, mdp.S)
        mdp._td_dense = cached  # type: ignore[attr-defined]
    return cached


def _never_ends(P_pi: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(k, S): the states from which each policy ends the episode with probability < 1.

    h(s) = P(an end state is reached | s) is 1 on the end states and h = P_pi h elsewhere;
    on the states that reach an end with positive probability the system (I - P_pi) h =
    P_pi 1_ends is non-singular (they are transient), and 0 elsewhere."""
    k, S = P_pi.shape[:2]
    reach = np.broadcast_to(ends, (k, S)).copy()
    while True:  # positive probability: a fixed point of reach <- ends | (P_pi reach > 0)
        new = reach | (np.einsum("kst,kt->ks", P_pi > 0, reach.astype(float)) > 0)
        if (new == reach).all():
            break
        reach = new
    inner = reach & ~ends
    Pin = np.where(inner[:, :, None] & inner[:, None, :], P_pi, 0.0)
    b = np.einsum("kst,t->ks", P_pi, ends.astype(float)) * inner
    M = np.eye(S)[None] - Pin
    M[~inner] = np.eye(S)[np.nonzero(~inner)[1]]
    h = np.linalg.solve(M, b[..., None])[..., 0]
    h = np.where(ends, 1.0, np.where(inner, h, 0.0))
    return h < 1.0 - 1e-9


def reachable(mdp: TabularMDP, start: np.ndarray) -> np.ndarray:
    """(S,) bool: the states that some sequence of available actions reaches from the
    states in ``start`` (a breadth-first search on the graph of P)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import breadth_first_order

    S, A = mdp.S, mdp.A
    graph = sp.csr_matrix((np.ones(mdp.P_eff.nnz), mdp.P_eff.indices,
                           mdp.P_eff.indptr), shape=(S * A, S))
    by_state = sp.csr_matrix(sp.kron(sp.eye(S), np.ones((1, A))) @ graph)  # (S, S)
    seen = np.zeros(S, dtype=bool)
    for s0 in np.flatnonzero(start):
        if not seen[s0]:
            seen[breadth_first_order(by_state, int(s0), return_predecessors=False)] = True
    return seen
