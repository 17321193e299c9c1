"""Bellman backups (lesson section 71.4), written as the equations.

    Q(s,a)     = R(s,a) + gamma sum_s' P(s'|s,a) V(s')       backup of V     (bellman_backup)
    (T V)(s)   = max_a Q(s,a)                                optimality      (max_over_actions)
    (T^pi V)(s) = sum_a pi(a|s) Q(s,a)                       policy operator (bellman_residual)

With P stored as CSR (S*A, S), row s*A + a = P(.|s,a), the sum over s' for every (s, a) is
one sparse mat-vec: Q = R + (P @ (gamma V)).reshape(S, A). That product runs on the fast
kernel of ``rlfoundations.mdp.kernel`` (threads, cache blocking), built once per model and
cached here; nothing else touches it.
"""

from __future__ import annotations

import weakref

import numpy as np

from .kernel import SweepOperator

_OPERATORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def operator(mdp) -> SweepOperator:
    """The sweep operator of ``mdp``'s effective P (built on first use, kept with the model)."""
    op = _OPERATORS.get(mdp)
    if op is None:
        op = _OPERATORS[mdp] = SweepOperator(mdp.P_eff)
    return op


def bellman_backup(mdp, V: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Q(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) V(s'), shape (S, A).

    Terminal states get Q = 0 and unavailable actions Q = -inf.
    """
    V = np.asarray(V, dtype=np.float64)
    if V.shape != (mdp.S,):
        raise ValueError(f"V must have shape (S,) = ({mdp.S},); got {V.shape}")
    # One pass: Q starts as R and the kernel adds P @ (gamma V) (gamma scales S numbers,
    # not S*A). gamma V = 0 (V_0 = 0, or gamma = 0) needs no pass over P: Q = R exactly.
    gV = mdp.gamma * V
    R = mdp.R_eff.reshape(-1)
    if not gV.any():
        flat = R.copy() if out is None else out.reshape(-1)
        if out is not None:
            np.copyto(flat, R)
    else:
        flat = operator(mdp).matvec(gV, None if out is None else out.reshape(-1), init=R)
    Q = flat.reshape(mdp.S, mdp.A)
    if mdp.has_mask:
        Q[~mdp.q_mask] = -np.inf
    return Q


def max_over_actions(mdp, Q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """V(s) = max_a Q(s,a), shape (S,); 0 at terminal states (even if no action is available)."""
    if out is None:
        out = np.empty(mdp.S)
    # A strided maximum per action column is faster than a reduce over a length-A axis.
    np.copyto(out, Q[:, 0])
    for a in range(1, mdp.A):  # a loop over actions, not states
        np.maximum(out, Q[:, a], out=out)
    if mdp.terminal.any():
        out[mdp.terminal] = 0.0
    return out


def q_from_v(mdp, V: np.ndarray) -> np.ndarray:
    """Q(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) V(s'), shape (S, A) (lesson 71.4).

    With V = V^pi this is Q^pi; with V = V* it is Q*. Terminal states get 0, unavailable
    actions -inf.
    """
    return bellman_backup(mdp, V)


def advantage(Q: np.ndarray, V: np.ndarray | None = None) -> np.ndarray:
    """A(s,a) = Q(s,a) - V(s), shape (S, A) (lesson 71.3).

    With V omitted, V(s) = max_a Q(s,a), so max_a A(s,a) = 0 (the optimal advantage A*
    when Q = Q*). Unavailable actions (Q = -inf) keep A = -inf.
    """
    Q = np.asarray(Q, dtype=np.float64)
    if V is None:
        V = Q.max(axis=1)
    V = np.asarray(V, dtype=np.float64)
    if V.shape != Q.shape[:1]:
        raise ValueError(f"V must have shape (S,) = ({Q.shape[0]},); got {V.shape}")
    return Q - V[:, None]


def bellman_residual(mdp, V: np.ndarray, policy: np.ndarray | None = None) -> float:
    """||T V - V||_inf: the optimality operator, or T^pi when ``policy`` (S, A) is given.

    For gamma < 1 it bounds the distance to the fixed point:
    ||V - V*||_inf <= ||T V - V||_inf / (1 - gamma).
    """
    V = np.asarray(V, dtype=np.float64)
    Q = bellman_backup(mdp, V)
    if policy is None:
        TV = max_over_actions(mdp, Q)
    else:
        pi = mdp.check_policy(policy)
        TV = np.einsum("sa,sa->s", pi, np.where(np.isfinite(Q), Q, 0.0))
        TV[mdp.terminal] = 0.0
    return float(np.max(np.abs(TV - V), initial=0.0))
