"""Policy evaluation, value iteration and policy iteration (lesson sections 71.3-71.4).

Bellman expectation equation (policy evaluation):

    V^pi(s) = sum_a pi(a|s) sum_s' P(s'|s,a) [R(s,a) + gamma V^pi(s')]
    Q^pi(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) sum_a' pi(a'|s') Q^pi(s',a')

in matrix form (I - gamma P_pi) V^pi = R_pi, with P_pi (S, S) and R_pi (S,).

Bellman optimality equation (value iteration, policy iteration):

    V*(s) = max_a [R(s,a) + gamma sum_s' P(s'|s,a) V*(s')]

Stopping rules (gamma < 1). T is a gamma-contraction in the sup norm, so for any V

    ||T V - V*||_inf <= gamma / (1 - gamma) ||T V - V||_inf                        (sup bound)

and, when every row of P sums to 1 (no terminal states), the tighter bounds of MacQueen
(Puterman 1994, Thm 6.6.3), with d = T V - V and c = gamma / (1 - gamma):

    T V + c min_s d(s)  <=  V*  <=  T V + c max_s d(s)                           (span bound)

Since T V >= V + min_s d(s) componentwise (and <= V + max d), the span bound also reads,
at the point V itself,

    V + min_s d(s) / (1 - gamma)  <=  V*  <=  V + max_s d(s) / (1 - gamma)      (span bound at V)

Value iteration stops as soon as a bound (the sup bound, with terminal states) is <= tol,
so ||V - V*||_inf <= tol; ``result.bound`` reports the bound reached. With the span bound it
returns, if (max d - min d) / (2 (1 - gamma)) <= tol, V_k + (max d + min d) / (2 (1 - gamma)),
whose Q is Q_k + gamma (max d + min d) / (2 (1 - gamma)), with Q_k the backup that gave
T V_k (exact when the rows of P sum to 1, as the span bound assumes: construction allows
|sum - 1| <= 1e-8), so the final Q, policy and residual cost no extra backup; else
T V_k + c (max d + min d) / 2 (error at most c (max d - min d) / 2) and one more backup.

gamma = 1 (episodic MDPs with terminal states): there is no contraction; the iterative
methods stop when ||V_{k+1} - V_k||_inf <= tol, which is *not* a bound on the error
(``result.bound`` is inf). The exact evaluation first checks that from every state the
policy reaches a terminal state (or a closed set of zero-reward states, whose value is 0);
otherwise (I - P_pi) is singular and a ValueError names the states.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from .bellman import advantage, bellman_backup, max_over_actions, operator
from .kernel import SweepOperator
from .model import TabularMDP
from .policies import greedy_policy, uniform_policy

DIRECT_SOLVE_MAX_S = 500  # above this (and gamma < 1) exact evaluation uses GMRES (LU fill-in)


@dataclass
class SolveResult:
    """What a solver returns.

    V (S,), Q (S, A) (-inf for unavailable actions), policy (S, A): the greedy policy of Q
    for the optimal solvers, the evaluated policy for ``policy_evaluation``. ``iterations``:
    sweeps (value iteration, iterative evaluation), policy evaluations (policy iteration)
    or outer steps (modified PI). ``residual`` = ||T V - V||_inf at the returned V (T^pi for
    evaluation). ``bound``: the guaranteed ||V - V*||_inf (or ||V - V^pi||_inf); inf where
    none holds (gamma = 1). ``trace``: V_0, V_1, ..., V_k as a (k+1, S) array when asked.
    """

    V: np.ndarray
    Q: np.ndarray
    policy: np.ndarray
    iterations: int
    residual: float
    bound: float
    converged: bool
    method: str
    gamma: float
    trace: np.ndarray | None = field(default=None, repr=False)

    @property
    def A(self) -> np.ndarray:
        """A(s,a) = Q(s,a) - V(s), shape (S, A)."""
        return advantage(self.Q, self.V)


# ------------------------------------------------------------------ helpers

SPAN_ROW_SUM_TOL = 1e-12


def _check_tol(tol: float) -> None:
    if tol < 0 or not np.isfinite(tol):
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")


def _span_ok(mdp: TabularMDP) -> bool:
    """Whether the span (MacQueen) bounds hold: no terminal states, no leaking rows, and every
    live row of P sums to 1 to 1e-12. They need T(V + c) = T V + gamma c; with rows off by
    the 1e-8 the model accepts, the error gamma c 1e-8 / (1 - gamma) can exceed tol, so such
    models use the sup-norm bound, which holds for any substochastic P."""
    return (not mdp.terminal.any() and not mdp.leaks.any()
            and mdp.row_sum_error <= SPAN_ROW_SUM_TOL)


class Stop(NamedTuple):
    """The verdict of :func:`stopping_rule` after one sweep V -> T V."""

    done: bool
    """Stop now: the returned point is within ``bound`` of the fixed point."""
    at_V: bool
    """Return V + shift (the span bound read at V; no new backup needed), not T V + shift."""
    shift: float
    bound: float


def stopping_rule(d: np.ndarray, gamma: float, tol: float, span: bool) -> Stop:
    """When to stop iterating a gamma-contraction T, from d = T V - V (module docstring).

        gamma = 1          stop when ||d||_inf <= tol (no bound: ``bound`` is inf)
        span, at V         (max d - min d) / (2 (1 - gamma)) <= tol: return
                           V + (max d + min d) / (2 (1 - gamma))
        span, at T V       c (max d - min d) / 2 <= tol: return T V + c (max d + min d) / 2
        sup                c ||d||_inf <= tol: return T V,   c = gamma / (1 - gamma)
    """
    d_max, d_min = float(d.max()), float(d.min())
    if gamma >= 1.0:
        return Stop(max(d_max, -d_min) <= tol, False, 0.0, np.inf)
    c = gamma / (1.0 - gamma)
    if span:
        at_v = (d_max - d_min) / (2.0 * (1.0 - gamma))
        if at_v <= tol:
            return Stop(True, True, (d_max + d_min) / (2.0 * (1.0 - gamma)), at_v)
        bound = c * (d_max - d_min) / 2.0
        return Stop(bound <= tol, False, c * (d_max + d_min) / 2.0, bound)
    bound = c * max(d_max, -d_min)
    return Stop(bound <= tol, False, 0.0, bound)


def _onehot(actions: np.ndarray, A: int) -> np.ndarray:
    pi = np.zeros((actions.shape[0], A))
    pi[np.arange(actions.shape[0]), actions] = 1.0
    return pi


def _greedy(Q: np.ndarray) -> np.ndarray:
    """greedy_policy(Q) (ties to the lowest action index) without its O(S A) input checks.

    numpy's argmax picks a row's first NaN, so if the chosen Q of every row is > -inf, Q
    holds no NaN and every state has an available action: the result is exactly
    greedy_policy's. Otherwise greedy_policy runs and raises its own error."""
    best = np.argmax(Q, axis=1)
    if not (Q[np.arange(Q.shape[0]), best] > -np.inf).all():
        return greedy_policy(Q)
    return _onehot(best, Q.shape[1])


def _final(mdp: TabularMDP, V: np.ndarray, Q: np.ndarray | None = None, **kw) -> SolveResult:
    """The result at V: Q = backup(V) (unless given), its greedy policy, and the residual
    ||T V - V||_inf."""
    if Q is None:
        Q = bellman_backup(mdp, V)
    TV = max_over_actions(mdp, Q)
    residual = float(np.max(np.abs(TV - V), initial=0.0))
    return SolveResult(V=V, Q=Q, policy=_greedy(Q), residual=residual,
                       gamma=mdp.gamma, **kw)


def _reaches(graph: sp.csr_matrix, targets: np.ndarray) -> np.ndarray:
    """Boolean (S,): states with a path to a target state in ``graph`` (edge s -> s')."""
    S = graph.shape[0]
    # Reverse the graph and add a virtual source S with an edge to every target.
    g = sp.csr_matrix(graph, dtype=np.float64).T.tocsr()
    t = np.flatnonzero(targets)
    extra = sp.csr_matrix((np.ones(t.size), (np.full(t.size, S), t)), shape=(S + 1, S + 1))
    g = sp.bmat([[g, None], [None, sp.csr_matrix((1, 1))]], format="csr") + extra
    order = csgraph.breadth_first_order(g, S, directed=True, return_predecessors=False)
    reached = np.zeros(S + 1, dtype=bool)
    reached[order] = True
    return reached[:S]


def _describe(mdp: TabularMDP, states: np.ndarray, limit: int = 6) -> str:
    idx = np.flatnonzero(states)
    names = ", ".join(mdp.state_label(s) for s in idx[:limit])
    more = f" and {idx.size - limit} more" if idx.size > limit else ""
    return f"{idx.size} state(s): {names}{more}"


def _episodic_pins(mdp: TabularMDP, P_pi: sp.csr_matrix, R_pi: np.ndarray) -> np.ndarray:
    """gamma = 1: states whose value is 0 (terminal, or in a closed zero-reward class).

    Raises ValueError if some state cannot reach them: (I - P_pi) would be singular.
    """
    S = mdp.S
    n, labels = csgraph.connected_components(P_pi, directed=True, connection="strong")
    coo = P_pi.tocoo()
    leaving = labels[coo.row] != labels[coo.col]
    open_class = np.zeros(n, dtype=bool)
    open_class[labels[coo.row[leaving]]] = True
    # missing mass (missing_mass="terminates") ends the episode: those states reach the end
    ends = ~mdp.terminal & (np.asarray(P_pi.sum(axis=1)).ravel() < 1.0 - 1e-8)
    open_class[labels[ends]] = True
    reward = np.bincount(labels, weights=np.abs(R_pi), minlength=n)
    pinned = ((~open_class) & (reward == 0.0))[labels] | mdp.terminal
    bad = ~_reaches(P_pi, pinned | ends) if not pinned.all() else np.zeros(S, dtype=bool)
    if bad.any():
        raise ValueError(
            f"gamma = 1 and the policy never reaches a terminal state from {_describe(mdp, bad)}"
            "; their values are infinite or undefined. Mark terminal states, use a policy that "
            "reaches one, or use gamma < 1")
    return pinned


def _solve_linear(M: sp.csr_matrix, b: np.ndarray, direct: bool) -> np.ndarray:
    """Solve M V = b: sparse LU (direct) or GMRES to ||M V - b||_2 <= 1e-12 ||b||_2.

    GMRES's error then obeys ||V - V^pi||_inf <= ||M V - b||_inf / (1 - gamma), reported as
    the result's bound. It falls back to LU if GMRES stalls.
    """
    if direct or not np.any(b):
        return spla.spsolve(M.tocsc(), b) if np.any(b) else np.zeros_like(b)
    x, info = spla.gmres(M, b, rtol=1e-12, atol=0.0, restart=50, maxiter=40)
    if info != 0:  # pragma: no cover - GMRES stalled (slowly mixing chain, gamma near 1)
        return spla.spsolve(M.tocsc(), b)
    return x


# --------------------------------------------------------------- evaluation
def policy_evaluation(
    mdp: TabularMDP,
    policy: np.ndarray,
    method: str = "exact",
    tol: float = 1e-8,
    max_iter: int = 100_000,
    *,
    inplace: bool = False,
    iterations: int | None = None,
    trace: bool = False,
) -> SolveResult:
    """V^pi and Q^pi of a stochastic policy pi(a|s) given as an (S, A) array.

        V^pi(s) = E_pi[ sum_t gamma^t R(s_t, a_t) | s_0 = s ]                  (lesson 71.3)
                = sum_a pi(a|s) sum_s' P(s'|s,a) [R(s,a) + gamma V^pi(s')]     (lesson 71.4)
        Q^pi(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) V^pi(s')

    method="exact": the sparse linear solve (I - gamma P_pi) V = R_pi (LU for small S or
    gamma = 1, else GMRES to a relative residual of 1e-13). method="iterative": synchronous
    sweeps V_{k+1} = R_pi + gamma P_pi V_k (``inplace=True``: Gauss-Seidel sweeps, still a
    gamma-contraction, done as one sparse triangular solve per sweep), stopped when the
    bound of the module docstring guarantees ||V - V^pi||_inf <= tol. ``iterations=K`` runs
    exactly K sweeps instead (the bound is then reported, not enforced).
    """
    if method not in ("exact", "iterative"):
        raise ValueError(f"method must be 'exact' or 'iterative', got {method!r}")
    _check_tol(tol)
    pi = mdp.check_policy(policy)
    pi[mdp.terminal] = uniform_policy(mdp.q_mask[mdp.terminal])
    gamma, S = mdp.gamma, mdp.S
    P_pi, R_pi = mdp.P_pi(pi), mdp.R_pi(pi)
    pinned = _episodic_pins(mdp, P_pi, R_pi) if gamma >= 1.0 else mdp.terminal
    if gamma >= 1.0 and pinned.any():
        keep = sp.diags_array((~pinned).astype(np.float64), format="csr")
        P_pi = sp.csr_matrix(keep @ P_pi)
        R_pi = np.where(pinned, 0.0, R_pi)
    traj = None
    if method == "exact":
        M = sp.csr_matrix(sp.eye_array(S, format="csr") - gamma * P_pi)
        V = _solve_linear(M, R_pi, direct=S <= DIRECT_SOLVE_MAX_S or gamma >= 1.0)
        V[pinned] = 0.0
        its, bound, converged = 1, 0.0, True
    else:
        V, its, bound, converged, traj = _iterate_policy(
            mdp, P_pi, R_pi, tol, max_iter, inplace, iterations, trace)
    Q = bellman_backup(mdp, V)
    TV = np.einsum("sa,sa->s", pi, np.where(np.isfinite(Q), Q, 0.0))
    TV[mdp.terminal] = 0.0
    residual = float(np.max(np.abs(TV - V), initial=0.0))
    if method == "exact" and gamma < 1.0:
        bound = residual / (1.0 - gamma)
    elif method == "exact":
        bound = np.inf if residual > 1e-9 else 0.0
    name = "evaluate-exact" if method == "exact" else (
        "evaluate-gauss-seidel" if inplace else "evaluate-iterative")
    return SolveResult(V=V, Q=Q, policy=pi, iterations=its, residual=residual, bound=bound,
                       converged=converged, method=name, gamma=gamma, trace=traj)


def _iterate_policy(mdp, P_pi, R_pi, tol, max_iter, inplace, iterations, trace):
    """V_{k+1} = R_pi + gamma P_pi V_k (Jacobi), or Gauss-Seidel sweeps (``inplace``)."""
    gamma, S = mdp.gamma, mdp.S
    V = np.zeros(S)
    traj: list[np.ndarray] = [V.copy()] if trace else []
    span = _span_ok(mdp) and not inplace and iterations is None
    if inplace:  # (I - gamma L) V' = R_pi + gamma U V, L/U: the strictly lower/upper parts
        lower = sp.csr_matrix(sp.tril(P_pi, k=-1, format="csr") * (-gamma)
                              + sp.eye_array(S, format="csr"))
        upper = sp.csr_matrix(sp.triu(P_pi, k=0, format="csr"))
    else:
        op = SweepOperator(P_pi)
    stop, k = Stop(False, False, 0.0, np.inf), 0
    for step in range(1, (iterations or max_iter) + 1):  # a loop over sweeps, each vectorized
        k = step
        if inplace:
            rhs = R_pi + gamma * (upper @ V)
            TV = spla.spsolve_triangular(lower, rhs, lower=True, unit_diagonal=True)
        else:
            TV = op.matvec(gamma * V, init=R_pi)  # R_pi + gamma P_pi V in one pass
        stop = stopping_rule(TV - V, gamma, tol, span)
        if stop.done and stop.at_V and iterations is None:
            V = V + stop.shift
            break
        V = TV
        if trace:
            traj.append(V.copy())
        if stop.done and iterations is None:
            V = V + stop.shift
            break
    converged = stop.done
    if iterations is not None:
        converged = gamma < 1.0 and stop.bound <= tol
    return V, k, stop.bound, converged, (np.array(traj) if trace else None)


# ---------------------------------------------------------- value iteration
def _check_episodic(mdp: TabularMDP) -> None:
    """gamma = 1: every state must reach the end of the episode (a terminal or absorbing
    state, or a row with missing mass) under some action sequence."""
    ends = mdp.terminal | mdp.absorbing
    if ends.all():
        return
    P = mdp.P_eff.tocoo()
    graph = sp.csr_matrix((np.ones(P.nnz), (P.row // mdp.A, P.col)), shape=(mdp.S, mdp.S))
    ends = ends | mdp.leaks.reshape(mdp.S, mdp.A).any(axis=1)
    bad = ~_reaches(graph, ends)
    if bad.any():
        raise ValueError(f"gamma = 1 and no policy reaches a terminal state from "
                         f"{_describe(mdp, bad)}; mark terminal states or use gamma < 1")


def value_iteration_reference(mdp: TabularMDP, tol: float = 1e-8,
                              max_iter: int = 100_000) -> np.ndarray:
    """The textbook loop, kept to be read and as the test oracle of :func:`value_iteration`:

        V_0 = 0;  V_{k+1}(s) = max_a [R(s,a) + gamma sum_s' P(s'|s,a) V_k(s')]

    until ||V_{k+1} - V_k||_inf <= tol (1 - gamma) / gamma, which guarantees
    ||V_{k+1} - V*||_inf <= tol (gamma < 1); at gamma = 1 until ||V_{k+1} - V_k|| <= tol.
    Plain scipy and numpy, no buffers, no threads, no extrapolation.
    """
    S, A, gamma = mdp.S, mdp.A, mdp.gamma
    eps = tol * (1.0 - gamma) / gamma if 0.0 < gamma < 1.0 else tol
    V = np.zeros(S)
    for _ in range(max_iter):
        Q = mdp.R_eff + gamma * (mdp.P_eff @ V).reshape(S, A)
        Q[~mdp.q_mask] = -np.inf
        V_next = np.where(mdp.terminal, 0.0, Q.max(axis=1))
        if np.max(np.abs(V_next - V)) <= eps:
            return V_next
        V = V_next
    return V


def value_iteration(
    mdp: TabularMDP,
    tol: float = 1e-6,
    max_iter: int = 100_000,
    trace: bool = False,
    *,
    iterations: int | None = None,
    V0: np.ndarray | None = None,
    extrapolate: bool = True,
) -> SolveResult:
    """V*, Q* and the greedy policy by value iteration.

        Q_k(s,a)   = R(s,a) + gamma sum_s' P(s'|s,a) V_k(s')         (bellman_backup)
        V_{k+1}(s) = max_a Q_k(s,a),   V_0 = 0 (or V0)                (max_over_actions)

    Stops by :func:`stopping_rule`, which guarantees ||V - V*||_inf <= tol for gamma < 1:
    with ``extrapolate`` and no terminal states, at the midpoint of MacQueen's span bounds
    (read at V_k, which needs no further backup, or at V_{k+1}), else at V_{k+1}.
    V_0 = 0 makes the first backup Q_0 = R, with no pass over P. gamma = 1: stops when
    ||V_{k+1} - V_k||_inf <= tol (no bound; greedy ties may then pick a zero-reward
    self-loop). ``iterations=K`` runs exactly K sweeps and returns V_K (the lesson's
    exercise). ``trace=True`` keeps V_0, ..., V_k. :func:`value_iteration_reference` is
    the same method as a textbook loop.
    """
    _check_tol(tol)
    if iterations is not None and iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if mdp.gamma >= 1.0 and iterations is None:
        _check_episodic(mdp)
    V = _initial_values(mdp, V0)
    traj: list[np.ndarray] | None = [V.copy()] if trace else None
    operator(mdp)
    if iterations is None:
        span = extrapolate and _span_ok(mdp)
        V, Q_at_V, k, stop = _sweep_until_stop(mdp, V, tol, max_iter, span, traj)
        bound, converged = stop.bound, stop.done
    else:
        V, k, bound = _sweep_exactly(mdp, V, iterations, tol, traj)
        Q_at_V, converged = None, mdp.gamma < 1.0 and bound <= tol
    return _final(mdp, V.copy(), Q_at_V, iterations=k, bound=float(bound),
                  converged=converged, method="value-iteration",
                  trace=None if traj is None else np.array(traj))


def _initial_values(mdp: TabularMDP, V0: np.ndarray | None) -> np.ndarray:
    """V_0: zeros, or a copy of ``V0`` (S,); 0 at terminal states either way."""
    V = np.zeros(mdp.S) if V0 is None else np.array(V0, dtype=np.float64)
    if V.shape != (mdp.S,):
        raise ValueError(f"V0 must have shape (S,) = ({mdp.S},); got {V.shape}")
    V[mdp.terminal] = 0.0
    return V


def _sweep_until_stop(mdp: TabularMDP, V: np.ndarray, tol: float, max_iter: int, span: bool,
                      traj: list[np.ndarray] | None
                      ) -> tuple[np.ndarray, np.ndarray | None, int, Stop]:
    """V_{k+1} = max_a Q_k from V_0 = ``V`` (updated in place) until :func:`stopping_rule`
    stops, at most ``max_iter`` sweeps. Returns V with the rule's shift added, Q at that V
    when the rule stopped at V_k (None when at V_{k+1}: the caller backs it up), the number
    of sweeps k and the rule's last Stop. ``traj`` gets V_1, ..., V_k."""
    gamma = mdp.gamma
    Q, TV = np.empty((mdp.S, mdp.A)), np.empty(mdp.S)  # buffers, reused by every sweep
    stop, k = Stop(False, False, 0.0, np.inf), 0
    for k in range(1, max_iter + 1):
        bellman_backup(mdp, V, out=Q)   # Q_k = R + gamma P V_k
        max_over_actions(mdp, Q, out=TV)  # V_{k+1} = max_a Q_k
        stop = stopping_rule(TV - V, gamma, tol, span)
        if traj is not None:
            traj.append(TV.copy())
        if stop.done and stop.at_V:  # V_k + shift, whose Q is Q_k + gamma shift (rows sum to 1)
            V += stop.shift
            return V, Q + gamma * stop.shift, k, stop
        V, TV = TV, V  # V_{k+1}
        if stop.done:
            V += stop.shift
            break
    return V, None, k, stop


def _sweep_exactly(mdp: TabularMDP, V: np.ndarray, iterations: int, tol: float,
                   traj: list[np.ndarray] | None) -> tuple[np.ndarray, int, float]:
    """V_K after exactly K = ``iterations`` sweeps from V_0 = ``V``, K, and the sup bound of
    :func:`stopping_rule` read at V_K (inf for K = 0). ``traj`` gets V_1, ..., V_K."""
    Q, TV = np.empty((mdp.S, mdp.A)), np.empty(mdp.S)  # buffers, reused by every sweep
    for _ in range(iterations):
        bellman_backup(mdp, V, out=Q)   # Q_k = R + gamma P V_k
        max_over_actions(mdp, Q, out=TV)  # V_{k+1} = max_a Q_k
        if traj is not None:
            traj.append(TV.copy())
        V, TV = TV, V  # V_{k+1}
    if iterations == 0:
        return V, 0, np.inf
    return V, iterations, stopping_rule(V - TV, mdp.gamma, tol, False).bound


# --------------------------------------------------------- policy iteration
def _improve(Q: np.ndarray, current: np.ndarray | None) -> np.ndarray:
    """argmax_a Q(s,a), keeping the current action where it ties the max (no cycling)."""
    best = np.argmax(Q, axis=1)
    if current is None:
        return best
    rows = np.arange(Q.shape[0])
    qmax = Q[rows, best]
    keep = Q[rows, current] >= qmax - 1e-12 * (1.0 + np.abs(qmax))
    return np.where(keep, current, best)


def policy_iteration(
    mdp: TabularMDP,
    policy: np.ndarray | None = None,
    max_iter: int = 1_000,
) -> SolveResult:
    """Policy iteration with exact evaluation.

        evaluate: (I - gamma P_pi) V^pi = R_pi
        improve:  pi'(s) = argmax_a Q^pi(s,a)    (ties keep the current action)

    Starts from ``policy`` (default: uniform over the available actions, which is proper
    in episodic MDPs where any policy that tries every action reaches a terminal state) and
    stops when the policy no longer changes; ``iterations`` counts evaluations.
    ``max_iter=0`` evaluates the starting policy only: no improvement, that policy returned.
    """
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0, got {max_iter}")
    A = mdp.A
    pi = uniform_policy(mdp.q_mask) if policy is None else mdp.check_policy(policy)
    if max_iter == 0:
        ev = policy_evaluation(mdp, pi, method="exact")
        res = _final(mdp, ev.V, iterations=0, bound=np.inf, converged=False,
                     method="policy-iteration")
        res.policy = pi
        if mdp.gamma < 1.0:
            res.bound = res.residual / (1.0 - mdp.gamma)
        return res
    current = None
    converged, k = False, 0
    for step in range(1, max_iter + 1):  # a loop over policies, each step vectorized
        k = step
        ev = policy_evaluation(mdp, pi, method="exact")
        new = _improve(ev.Q, current)
        if current is not None and np.array_equal(new, current):
            converged = True
            break
        current = new
        pi = _onehot(new, A)
    V = ev.V
    res = _final(mdp, V, iterations=k, bound=np.inf, converged=converged,
                 method="policy-iteration")
    res.bound = res.residual / (1.0 - mdp.gamma) if mdp.gamma < 1.0 else (
        0.0 if converged and res.residual <= 1e-9 else np.inf)
    return res


def modified_policy_iteration(
    mdp: TabularMDP,
    m: int = 20,
    tol: float = 1e-6,
    max_iter: int = 100_000,
    trace: bool = False,
) -> SolveResult:
    """Modified policy iteration (Puterman 1994, 6.5): greedy step, then m-1 sweeps of T^pi.

        pi_{k+1}(s) = argmax_a Q_k(s,a),   V_{k+1} = (T^{pi_{k+1}})^m V_k

    m = 1 is value iteration, m -> inf policy iteration. Stops by :func:`stopping_rule` on
    the greedy sweep, as :func:`value_iteration` (``||V - V*||_inf <= tol`` for gamma < 1).
    """
    if m < 1:
        raise ValueError(f"m must be >= 1, got {m}")
    _check_tol(tol)
    gamma, S, A = mdp.gamma, mdp.S, mdp.A
    if gamma >= 1.0:
        _check_episodic(mdp)
    span = _span_ok(mdp)
    V = np.zeros(S)
    traj: list[np.ndarray] = [V.copy()] if trace else []
    stop, k = Stop(False, False, 0.0, np.inf), 0
    for step in range(1, max_iter + 1):  # a loop over outer steps, each vectorized
        k = step
        Q = bellman_backup(mdp, V)
        TV = max_over_actions(mdp, Q)
        stop = stopping_rule(TV - V, gamma, tol, span)
        if stop.done:
            V = (V if stop.at_V else TV) + stop.shift
            if trace:
                traj.append(V.copy())
            break
        pi = _onehot(np.argmax(Q, axis=1), A)
        P_pi, R_pi = mdp.P_pi(pi), mdp.R_pi(pi)
        V = TV
        for _ in range(m - 1):  # partial evaluation sweeps
            V = R_pi + gamma * (P_pi @ V)
        V[mdp.terminal] = 0.0
        if trace:
            traj.append(V.copy())
    return _final(mdp, V, iterations=k, bound=float(stop.bound), converged=stop.done,
                  method="modified-policy-iteration",
                  trace=np.array(traj) if trace else None)
