"""The finite MDP (S, A, P, R, gamma) of lesson section 71.1, stored sparsely.

Storage. The transition probabilities P(s'|s,a) live in one CSR matrix of shape (S*A, S)
whose row ``s*A + a`` is the distribution P(.|s,a). A Bellman backup is then a single
sparse mat-vec,

    Q(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) V(s')   <=>   Q = R + gamma (P @ V).reshape(S, A),

and the (S*A,) result reshapes to (S, A) without a copy. Rewards are expected rewards
R(s,a) of shape (S, A); rewards R(s,a,s') of shape (A, S, S) are reduced on construction to
R(s,a) = sum_s' P(s'|s,a) R(s,a,s').

Terminal states have value 0 and never bootstrap: V(s) = Q(s,a) = 0 for a terminal s, so
their rows of P and R are ignored. Actions an ``action_mask`` marks unavailable get
Q(s,a) = -inf from the solvers, so no policy built from Q ever picks them.

Validation runs in O(nnz) (never O(S^2)) and raises ValueError naming the offending state,
action or row. Round-off is treated alike in both directions: a row may sum to 1 within
1e-8, and a probability within 1e-8 below 0 (a complement computed as 1 - sum) is read as
0; a real negative probability is refused.

Rows that sum to less than 1 (a truncated Poisson, as in Jack's car rental) are refused by
default; ``missing_mass="terminates"`` reads the missing mass as the probability that the
episode ends there, with value 0: Q(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) V(s') holds as
written, with sum_s' P(s'|s,a) <= 1.

Absorbing states: a state that every available action leaves only to itself, with reward
0, has V = 0 under every policy. At gamma = 1 such states count as terminal (``absorbing``),
so an episodic problem built the natural way (the gambler's 0 and 100 as self-loops) solves.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp

ROW_SUM_TOL = 1e-8  # |sum_s' P(s'|s,a) - 1| allowed on construction


def _is_sparse(x: Any) -> bool:
    return sp.issparse(x)


def _segment_sums(data: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """Sum of each CSR row's stored values, sequentially in O(nnz) (no gather)."""
    n = len(indptr) - 1
    out = np.zeros(n)
    counts = np.diff(indptr)
    nonempty = counts > 0
    if nonempty.any():
        # Empty rows hold no data, so consecutive nonempty starts delimit each row exactly.
        out[nonempty] = np.add.reduceat(data, indptr[:-1][nonempty])
    return out


class TabularMDP:
    """A finite MDP (S, A, P, R, gamma) with optional terminal states and action mask.

    Parameters
    ----------
    P : transition probabilities P(s'|s,a), one of
        * a dense array of shape (A, S, S), ``P[a, s, s']``;
        * a list of A scipy.sparse matrices of shape (S, S) (the mdptoolbox layout);
        * one scipy.sparse matrix of shape (S*A, S) whose row ``s*A + a`` is P(.|s,a).
    R : rewards, shape (S, A) for R(s,a); (A, S, S) (dense, or a list of A sparse (S, S))
        for R(s,a,s'), reduced to R(s,a) = sum_s' P(s'|s,a) R(s,a,s'); or (S,) for R(s).
    gamma : discount factor, 0 <= gamma <= 1.
    initial : initial-state distribution, shape (S,); uniform when omitted.
    state_names, action_names : labels used in errors, tables and JSON.
    terminal : terminal states, a boolean mask (S,) or a sequence of state indices.
        V(s) = 0 there and their rows of P and R are ignored (they may be all zero).
    action_mask : boolean (S, A), True where action a is available in state s. Every
        non-terminal state needs one available action; unavailable rows of P are ignored
        (they may be all zero).
    grid : (rows, cols) when the first rows*cols states are the cells of a grid, row-major
        (used only to draw tables).
    name : a label for tables.
    missing_mass : "error" (default): every live row of P sums to 1; "terminates": a row may
        sum to less, the rest being the probability that the episode ends (value 0).

    Attributes
    ----------
    S, A : numbers of states and actions.
    P : CSR (S*A, S), row s*A + a = P(.|s,a), as validated.
    R : (S, A) expected rewards R(s,a).
    gamma, initial (S,), terminal (S,) bool, action_mask (S, A) bool, missing_mass.
    q_mask : (S, A) bool, where Q(s,a) is defined: the available actions, and every action
        of a terminal state that has none available (its Q row is 0, not -inf).
    has_mask : whether some Q(s,a) is undefined (-inf in the solvers).
    P_eff, R_eff : P and R with the rows of terminal states and unavailable actions zeroed,
        what the Bellman backups use.
    absorbing : (S,) bool, non-terminal states that every available action keeps in place
        with reward 0.
    leaks : (S*A,) bool, live rows of P that sum to less than 1 (``missing_mass``).
    row_sum_error : max |sum_s' P(s'|s,a) - 1| over the live rows that do not leak.
    """

    def __init__(
        self,
        P: Any,
        R: Any,
        gamma: float,
        *,
        initial: Any = None,
        state_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
        terminal: Any = None,
        action_mask: Any = None,
        grid: tuple[int, int] | None = None,
        name: str | None = None,
        missing_mass: str = "error",
    ) -> None:
        if missing_mass not in ("error", "terminates"):
            raise ValueError(f"missing_mass must be 'error' or 'terminates', got {missing_mass!r}")
        self.missing_mass = missing_mass
        self.gamma = _check_gamma(gamma)
        self.P, self.S, self.A = _to_stacked_csr(P)
        S, A = self.S, self.A
        self.name = name or f"mdp(S={S}, A={A})"
        self.state_names = _check_names(state_names, S, "state_names", "S")
        self.action_names = _check_names(action_names, A, "action_names", "A")
        self.terminal = _check_terminal(terminal, S)
        self.action_mask = _check_mask(action_mask, S, A, self.terminal, self)
        # Where Q(s,a) is defined: available actions; every action of a terminal state that
        # has none available (so its Q row is 0, not -inf).
        self.q_mask = self.action_mask | (self.terminal & ~self.action_mask.any(axis=1))[:, None]
        self.has_mask = bool(not self.q_mask.all())
        self._check_probabilities()
        self.R = _to_expected_reward(R, self.P, S, A, self)
        self.initial = _check_initial(initial, S, self)
        if grid is not None:
            rows, cols = (int(g) for g in grid)
            if rows < 1 or cols < 1 or rows * cols > S:
                raise ValueError(f"grid must be (rows, cols) with rows*cols <= S={S}, got {grid}")
            grid = (rows, cols)
        self.grid = grid
        self._build_effective()

    # ----------------------------------------------------------------- labels
    def state_label(self, s: int) -> str:
        s = int(s)
        return f"s={s}" if self.state_names is None else f"s={s} ({self.state_names[s]!r})"

    def action_label(self, a: int) -> str:
        a = int(a)
        return f"a={a}" if self.action_names is None else f"a={a} ({self.action_names[a]!r})"

    def states(self) -> list[str]:
        return list(self.state_names) if self.state_names else [str(s) for s in range(self.S)]

    def actions(self) -> list[str]:
        return list(self.action_names) if self.action_names else [str(a) for a in range(self.A)]

    # ------------------------------------------------------------- validation
    def _row_label(self, row: int) -> str:
        s, a = divmod(int(row), self.A)
        return f"P(.|{self.state_label(s)}, {self.action_label(a)})"

    def _check_probabilities(self) -> None:
        P = self.P
        data = P.data
        bad = np.flatnonzero(~np.isfinite(data))
        if bad.size:
            k = int(bad[0])
            row = int(np.searchsorted(P.indptr, k, side="right") - 1)
            raise ValueError(f"{self._row_label(row)} has a non-finite probability "
                             f"{data[k]} at s'={int(P.indices[k])}; probabilities must be finite")
        if data.size and data.min() < -ROW_SUM_TOL:
            k = int(np.argmin(data))
            row = int(np.searchsorted(P.indptr, k, side="right") - 1)
            raise ValueError(f"{self._row_label(row)} has a negative probability {data[k]:.6g} "
                             f"at s'={int(P.indices[k])}; probabilities must be >= 0 "
                             f"(round-off down to -{ROW_SUM_TOL:g} is read as 0)")
        if data.size and data.min() < 0:  # round-off: clip to 0, on our own copy of P
            self.P = P = P.copy()
            np.maximum(P.data, 0.0, out=P.data)
            P.eliminate_zeros()
            data = P.data
        sums = _segment_sums(data, P.indptr)
        leaking = (sums < 1.0 - ROW_SUM_TOL) if self.missing_mass == "terminates" else \
            np.zeros(sums.shape, dtype=bool)
        off = (np.abs(sums - 1.0) > ROW_SUM_TOL) & ~leaking
        # Rows that are ignored (terminal states, unavailable actions) may also be all zero.
        ignored = (~self.action_mask | self.terminal[:, None]).ravel()
        off &= ~(ignored & (np.abs(sums) <= ROW_SUM_TOL))
        if off.any():
            row = int(np.flatnonzero(off)[0])
            extra = ("; an all-zero row is allowed only for a terminal state or an unavailable "
                     "action") if abs(sums[row]) <= ROW_SUM_TOL else ""
            if sums[row] < 1.0 and not extra:
                extra = ("; if the missing mass means the episode ends, pass "
                         "missing_mass='terminates'")
            raise ValueError(f"{self._row_label(row)} sums to {sums[row]:.10g}, not 1 "
                             f"(tolerance {ROW_SUM_TOL:g}){extra}")
        # How far the live rows are from summing to 1 (within ROW_SUM_TOL, by the check
        # above): the span bounds of value iteration hold only when this is ~0.
        live = ~ignored
        self.leaks = leaking & live
        self.row_sum_error = float(np.max(np.abs(sums[live & ~leaking] - 1.0), initial=0.0))

    def _build_effective(self) -> None:
        """P_eff, R_eff: rows of terminal states and unavailable actions zeroed."""
        ignored = (~self.action_mask | self.terminal[:, None]).ravel()
        if ignored.any():
            keep = (~ignored).astype(np.float64)
            P_eff = sp.diags_array(keep, format="csr") @ self.P
            P_eff = sp.csr_matrix(P_eff)
            P_eff.eliminate_zeros()
            self.P_eff = P_eff
            self.R_eff = np.where(ignored.reshape(self.S, self.A), 0.0, self.R)
        else:
            self.P_eff = self.P
            self.R_eff = self.R

    @functools.cached_property
    def absorbing(self) -> np.ndarray:
        """Non-terminal states that every available action keeps in place, reward 0 (S,);
        computed on first use (the gamma = 1 checks), O(S A log nnz)."""
        S, A = self.S, self.A
        rows = np.arange(S * A)
        stay = np.asarray(self.P_eff[rows, rows // A]).ravel()  # P(s|s,a), row s*A + a
        stays = (np.abs(stay - 1.0) <= ROW_SUM_TOL).reshape(S, A) & (self.R_eff == 0.0)
        return ~self.terminal & np.where(self.action_mask, stays, True).all(axis=1)

    # ------------------------------------------------------------ transforms
    def with_gamma(self, gamma: float) -> TabularMDP:
        """A shallow copy with another discount factor (validated, O(1))."""
        other = copy.copy(self)
        other.gamma = _check_gamma(gamma)
        return other

    def dense_P(self) -> np.ndarray:
        """P as a dense array of shape (A, S, S), ``P[a, s, s']`` (small MDPs only)."""
        if self.S * self.S * self.A > 50_000_000:
            raise ValueError(f"dense_P would need {self.S * self.S * self.A * 8 / 1e9:.1f} GB; "
                             "use mdp.P (CSR, shape (S*A, S)) instead")
        return self.P.toarray().reshape(self.S, self.A, self.S).transpose(1, 0, 2).copy()

    def check_policy(self, policy: Any) -> np.ndarray:
        """Validate a policy pi(a|s) and return it as a float64 (S, A) array.

        Accepts (S, A) probabilities, or (S,) integer actions (a deterministic policy).
        Rows of terminal states are not checked (they are never used).
        """
        pi = np.asarray(policy)
        S, A = self.S, self.A
        if pi.ndim == 1 and pi.shape == (S,) and not np.issubdtype(pi.dtype, np.integer):
            raise TypeError(f"policy of shape (S,) = ({S},) must hold integer actions; got dtype "
                            f"{pi.dtype} (for probabilities pass an (S, A) = ({S}, {A}) array)")
        if pi.ndim == 1 and pi.shape == (S,) and np.issubdtype(pi.dtype, np.integer):
            if pi.min(initial=0) < 0 or pi.max(initial=0) >= A:
                s = int(np.flatnonzero((pi < 0) | (pi >= A))[0])
                raise ValueError(f"policy action {int(pi[s])} at {self.state_label(s)} is not "
                                 f"in 0..{A - 1}")
            onehot = np.zeros((S, A))
            onehot[np.arange(S), pi] = 1.0
            pi = onehot
        if pi.shape != (S, A):
            raise ValueError(f"policy must have shape (S, A) = ({S}, {A}) or (S,) = ({S},) "
                             f"integer actions; got shape {pi.shape}")
        pi = np.array(pi, dtype=np.float64)  # a copy: callers may fill terminal rows
        live = ~self.terminal
        bad = live[:, None] & ~np.isfinite(pi)
        if bad.any():
            s, a = np.argwhere(bad)[0]
            raise ValueError(f"policy pi({self.action_label(a)}|{self.state_label(s)}) is not "
                             "finite")
        bad = live[:, None] & (pi < 0)
        if bad.any():
            s, a = np.argwhere(bad)[0]
            raise ValueError(f"policy pi({self.action_label(a)}|{self.state_label(s)}) = "
                             f"{pi[s, a]:.6g} is negative; probabilities must be >= 0")
        sums = pi.sum(axis=1)
        bad = live & (np.abs(sums - 1.0) > ROW_SUM_TOL)
        if bad.any():
            s = int(np.flatnonzero(bad)[0])
            raise ValueError(f"policy pi(.|{self.state_label(s)}) sums to {sums[s]:.10g}, not 1")
        if self.has_mask:
            bad = live[:, None] & ~self.action_mask & (pi > 0)
            if bad.any():
                s, a = np.argwhere(bad)[0]
                raise ValueError(f"policy puts probability {pi[s, a]:.6g} on unavailable "
                                 f"{self.action_label(a)} in {self.state_label(s)}")
        return pi

    def P_pi(self, policy: np.ndarray) -> sp.csr_matrix:
        """P_pi(s'|s) = sum_a pi(a|s) P(s'|s,a), CSR (S, S); terminal rows are zero. O(nnz)."""
        S, A = self.S, self.A
        pi = np.asarray(policy, dtype=np.float64)
        actions = np.argmax(pi, axis=1)
        if np.array_equal(pi[np.arange(S), actions], np.ones(S)):  # deterministic: pick rows
            out = self.P_eff[np.arange(S) * A + actions]
            out.eliminate_zeros()
            return out
        Pi = sp.csr_matrix(
            (np.asarray(policy, dtype=np.float64).ravel(), np.arange(S * A),
             np.arange(0, S * A + 1, A)), shape=(S, S * A))
        out = sp.csr_matrix(Pi @ self.P_eff)
        out.eliminate_zeros()
        return out

    def R_pi(self, policy: np.ndarray) -> np.ndarray:
        """R_pi(s) = sum_a pi(a|s) R(s,a), shape (S,); 0 at terminal states."""
        return np.einsum("sa,sa->s", np.asarray(policy, dtype=np.float64), self.R_eff)

    def __repr__(self) -> str:
        extra = []
        if self.terminal.any():
            extra.append(f"terminal={int(self.terminal.sum())}")
        if self.has_mask:
            extra.append("masked")
        tail = (", " + ", ".join(extra)) if extra else ""
        return (f"TabularMDP({self.name!r}, S={self.S}, A={self.A}, nnz={self.P.nnz}, "
                f"gamma={self.gamma}{tail})")


# --------------------------------------------------------------------- helpers
def _check_gamma(gamma: Any) -> float:
    try:
        g = float(gamma)
    except (TypeError, ValueError):
        raise TypeError(f"gamma must be a number in [0, 1], got {gamma!r}") from None
    if not np.isfinite(g) or not 0.0 <= g <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    return g


def _to_stacked_csr(P: Any) -> tuple[sp.csr_matrix, int, int]:
    """Any accepted P layout -> CSR (S*A, S) with row s*A + a, float64, int32 indices."""
    if isinstance(P, list | tuple) and P and all(_is_sparse(m) for m in P):
        stacked, S, A = _stack_sparse_per_action(P)
    elif _is_sparse(P):
        stacked, S, A = _stacked_from_sparse(P)
    else:
        stacked, S, A = _stack_dense(P)
    if S == 0 or A == 0:
        raise ValueError(f"P must have S >= 1 states and A >= 1 actions; got S={S}, A={A}")
    if stacked.indptr.dtype != np.int32 and stacked.nnz < 2**31 - 1:
        stacked.indptr = stacked.indptr.astype(np.int32)
        stacked.indices = stacked.indices.astype(np.int32)
    return stacked, S, A


def _stack_sparse_per_action(P: list | tuple) -> tuple[sp.csr_matrix, int, int]:
    """A sparse (S, S) matrix P[a] per action -> the stacked CSR (S*A, S)."""
    A = len(P)
    S = P[0].shape[0]
    for a, m in enumerate(P):
        if m.ndim != 2 or m.shape != (S, S):
            raise ValueError(f"P[{a}] has shape {m.shape}; every P[a] must be (S, S) = "
                             f"({S}, {S})")
    rows, cols, vals = [], [], []
    for a, m in enumerate(P):  # a loop over actions, not states
        c = sp.coo_matrix(m)
        rows.append(c.row.astype(np.int64) * A + a)
        cols.append(c.col)
        vals.append(c.data)
    stacked = sp.csr_matrix(
        (np.concatenate(vals).astype(np.float64),
         (np.concatenate(rows), np.concatenate(cols))), shape=(S * A, S))
    return stacked, S, A


def _stacked_from_sparse(P: Any) -> tuple[sp.csr_matrix, int, int]:
    """A sparse matrix already stacked (S*A, S) -> a float64 CSR matrix of it."""
    if P.ndim != 2 or P.shape[0] % max(P.shape[1], 1) or P.shape[1] == 0:
        raise ValueError(f"a single sparse P must have shape (S*A, S) (row s*A + a); "
                         f"got {P.shape}")
    S = P.shape[1]
    A = P.shape[0] // S
    stacked = P if P.format == "csr" else sp.csr_matrix(P)
    if not isinstance(stacked, sp.csr_matrix):
        stacked = sp.csr_matrix(stacked)
    if stacked.dtype != np.float64:
        stacked = stacked.astype(np.float64)
    return stacked, S, A


def _stack_dense(P: Any) -> tuple[sp.csr_matrix, int, int]:
    """A dense (A, S, S) array -> the stacked CSR (S*A, S)."""
    try:
        dense = np.asarray(P, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"P must be an array of shape (A, S, S), a list of A sparse (S, S) "
                        f"matrices or a sparse (S*A, S) matrix; got {type(P).__name__} "
                        f"({exc})") from None
    if dense.ndim != 3 or dense.shape[1] != dense.shape[2] or 0 in dense.shape:
        raise ValueError(f"P must have shape (A, S, S); got {dense.shape}")
    A, S = dense.shape[0], dense.shape[1]
    return sp.csr_matrix(dense.transpose(1, 0, 2).reshape(S * A, S)), S, A


def _to_expected_reward(R: Any, P: sp.csr_matrix, S: int, A: int, mdp: TabularMDP) -> np.ndarray:
    """R(s,a) of shape (S, A); from R(s,a,s') by R(s,a) = sum_s' P(s'|s,a) R(s,a,s')."""
    if isinstance(R, list | tuple) and R and all(_is_sparse(m) for m in R):
        if len(R) != A:
            raise ValueError(f"R as a list of sparse matrices needs A={A} entries, got {len(R)}")
        # Gather R(a, s, s') at the nonzeros of P: row s*A+a, column s'.
        rows = np.repeat(np.arange(S * A), np.diff(P.indptr))
        s, a = np.divmod(rows, A)
        vals = np.empty(P.nnz)
        for act in range(A):  # a loop over actions, not states
            m = sp.csr_matrix(R[act])
            if m.shape != (S, S):
                raise ValueError(f"R[{act}] has shape {m.shape}; expected (S, S) = ({S}, {S})")
            sel = a == act
            vals[sel] = np.asarray(m[s[sel], P.indices[sel]]).ravel()
        r = np.bincount(rows, weights=P.data * vals, minlength=S * A).reshape(S, A)
    else:
        try:
            r = np.asarray(R, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"R must be an array of shape (S, A), (A, S, S) or (S,); got "
                            f"{type(R).__name__}") from None
        if r.shape == (S,):
            r = np.repeat(r[:, None], A, axis=1)
        elif r.shape == (A, S, S):
            if not np.isfinite(r).all():
                a, s, s2 = np.argwhere(~np.isfinite(r))[0]
                raise ValueError(f"R(s'={s2}|{mdp.state_label(s)}, {mdp.action_label(a)}) is "
                                 "not finite; rewards must be finite")
            rows = np.repeat(np.arange(S * A), np.diff(P.indptr))
            s, a = np.divmod(rows, A)
            r = np.bincount(rows, weights=P.data * r[a, s, P.indices],
                            minlength=S * A).reshape(S, A)
        elif r.shape != (S, A):
            raise ValueError(f"R must have shape (S, A) = ({S}, {A}), (A, S, S) = ({A}, {S}, {S})"
                             f" or (S,) = ({S},); got {r.shape}")
    if not np.isfinite(r).all():
        s, a = np.argwhere(~np.isfinite(r))[0]
        raise ValueError(f"R({mdp.state_label(s)}, {mdp.action_label(a)}) = {r[s, a]} is not "
                         "finite; rewards must be finite")
    return np.ascontiguousarray(r, dtype=np.float64)


def _check_names(names: Sequence[str] | None, n: int, field: str, what: str):
    if names is None:
        return None
    names = tuple(str(x) for x in names)
    if len(names) != n:
        raise ValueError(f"{field} has {len(names)} entries; expected {what}={n}")
    if len(set(names)) != n:
        dup = next(x for i, x in enumerate(names) if x in names[:i])
        raise ValueError(f"{field} must be unique; {dup!r} appears more than once")
    return names


def _check_terminal(terminal: Any, S: int) -> np.ndarray:
    if terminal is None:
        return np.zeros(S, dtype=bool)
    t = np.asarray(terminal)
    if t.dtype == bool:
        if t.shape != (S,):
            raise ValueError(f"terminal as a boolean mask must have shape (S,) = ({S},); "
                             f"got {t.shape}")
        return t.copy()
    t = t.ravel()
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise TypeError(f"terminal must be a boolean mask (S,) or state indices; got {t.dtype}")
    bad = (t < 0) | (t >= S)
    if bad.any():
        raise ValueError(f"terminal state {int(t[bad][0])} is out of range 0..{S - 1}")
    mask = np.zeros(S, dtype=bool)
    mask[t.astype(np.int64)] = True
    return mask


def _check_mask(mask: Any, S: int, A: int, terminal: np.ndarray, mdp: TabularMDP) -> np.ndarray:
    if mask is None:
        return np.ones((S, A), dtype=bool)
    m = np.asarray(mask)
    if m.shape != (S, A):
        raise ValueError(f"action_mask must have shape (S, A) = ({S}, {A}); got {m.shape}")
    if m.dtype != bool:
        if not np.isin(m, (0, 1)).all():
            raise ValueError("action_mask must be boolean (True where the action is available)")
        m = m.astype(bool)
    empty = ~m.any(axis=1) & ~terminal
    if empty.any():
        s = int(np.flatnonzero(empty)[0])
        raise ValueError(f"action_mask leaves {mdp.state_label(s)} without an available action; "
                         "every non-terminal state needs one")
    return m.copy()


def _check_initial(initial: Any, S: int, mdp: TabularMDP) -> np.ndarray:
    if initial is None:
        return np.full(S, 1.0 / S)
    d = np.asarray(initial, dtype=np.float64)
    if d.shape != (S,):
        raise ValueError(f"initial must have shape (S,) = ({S},); got {d.shape}")
    bad = ~np.isfinite(d) | (d < 0)
    if bad.any():
        s = int(np.flatnonzero(bad)[0])
        raise ValueError(f"initial probability {d[s]} at {mdp.state_label(s)} must be finite "
                         "and >= 0")
    if abs(d.sum() - 1.0) > ROW_SUM_TOL:
        raise ValueError(f"initial sums to {d.sum():.10g}, not 1")
    return d
