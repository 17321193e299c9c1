"""Bellman backups (lesson section 71.4) as sparse mat-vecs, and the fast sweep kernel.

    Q(s,a) = R(s,a) + gamma sum_s' P(s'|s,a) V(s')          (backup of V)
    (T V)(s) = max_a Q(s,a)                                  (optimality operator)
    (T^pi V)(s) = sum_a pi(a|s) Q(s,a)                       (policy operator)

The kernel. ``P @ V`` with P in CSR (S*A, S) is bound by the random gather of V(s') once V
no longer fits in a core's L2 cache (about 2 GB/s with plain scipy on a random MDP of 1M
states). :class:`SweepOperator` splits the rows over threads (scipy's ``csr_matvec``
releases the GIL, so the threads run in parallel) and, for a large S on a long solve, splits
P into column blocks whose slice of V fits in L2 (stored as one CSR matrix with rows
(block, s*A+a) and block-local columns); each block accumulates into the same output,
out(s*A+a) += P_b(.|s,a) . V_b. Small models use a single block and a single thread.
There is no Python loop over states: the loops run over blocks and threads only.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

try:  # scipy's C++ kernels: in-place y += A x (releases the GIL), COO -> CSR counting sort
    from scipy.sparse._sparsetools import coo_tocsr as _coo_tocsr
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
except ImportError:  # pragma: no cover - scipy internals moved; public fallbacks below
    _csr_matvec = _coo_tocsr = None

L2_BYTES = 1 << 20  # target bytes of V per column block (half of a 2 MiB L2)
PARALLEL_NNZ = 1_000_000  # below this, one thread (2 threads: 1.7-2.7x slower at 0.2M-0.5M nnz)
_POOL: ThreadPoolExecutor | None = None


def num_threads() -> int:
    """Threads for the sweep: $RLF_NUM_THREADS, else the CPUs this process may use."""
    env = os.environ.get("RLF_NUM_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _pool(n: int) -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None or _POOL._max_workers < n:
        _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="rlf-sweep")
    return _POOL


def _column_blocks(P: sp.csr_matrix, width: int, nblocks: int):
    """CSR arrays of the (nblocks*n, width) matrix whose row b*n + r is row r of P restricted
    to columns [b*width, (b+1)*width), in local column numbers. One counting sort, O(nnz)."""
    n = P.shape[0]
    big = nblocks * n >= 2**31 - 1 or P.nnz >= 2**31 - 1
    itype = np.int64 if big else np.int32
    shift = width.bit_length() - 1  # width is a power of two
    rows = np.repeat(np.arange(n, dtype=itype), np.diff(P.indptr))
    bid = np.right_shift(P.indices, shift).astype(itype, copy=False)
    cols = np.bitwise_and(P.indices, width - 1).astype(itype, copy=False)
    bid *= n
    bid += rows  # the new row id, b*n + r
    del rows
    if _coo_tocsr is None:  # pragma: no cover
        m = sp.csr_matrix((P.data, (bid, cols)), shape=(nblocks * n, width))
        return m.indptr, m.indices, m.data
    indptr = np.empty(nblocks * n + 1, dtype=itype)
    indices = np.empty(P.nnz, dtype=itype)
    data = np.empty(P.nnz)
    _coo_tocsr(nblocks * n, width, P.nnz, bid, cols, P.data, indptr, indices, data)
    return indptr, indices, data


class SweepOperator:
    """y = P @ x for a CSR P of shape (n, S), threaded over rows, column-blocked when large.

    Plain mode runs scipy's kernel on P's own arrays, its rows split over threads. When S
    is too large for V to sit in L2 (``nblocks > 1``), the column-blocked copy is built
    after ``AUTO_BLOCK_AFTER`` mat-vecs (``blocked=None``, the default; it costs about as
    much as that many plain sweeps, so short solves never pay for it), at once
    (``blocked=True``) or never (``blocked=False``). Build cost O(nnz), one counting sort;
    memory: a second copy of P's indices and data, plus one row pointer per (block, row).
    """

    AUTO_BLOCK_AFTER = 8

    def __init__(self, P: sp.csr_matrix, threads: int | None = None,
                 block_bytes: int = L2_BYTES, blocked: bool | None = None) -> None:
        n, S = P.shape
        self.shape = (n, S)
        self.nnz = P.nnz
        self._P = P
        if threads is None:
            threads = 1 if P.nnz < PARALLEL_NNZ else num_threads()
        self.threads = max(1, min(int(threads), max(n, 1)))
        width = 1 << max(0, int(block_bytes // 8).bit_length() - 1)  # a power of two
        self.nblocks_wanted = max(1, -(-S // width))
        self._width = width
        self.calls = 0
        self._auto = blocked is None and self.nblocks_wanted > 1
        self._set_arrays(P.indptr, P.indices, P.data, S, 1)
        if blocked and self.nblocks_wanted > 1:
            self.block()
        cuts = np.linspace(0, n, self.threads + 1).astype(np.int64)
        self._rows = [(int(cuts[i]), int(cuts[i + 1])) for i in range(self.threads)]

    def _set_arrays(self, indptr, indices, data, width, nblocks) -> None:
        self.indptr, self.indices, self.data = indptr, indices, data
        self.width, self.nblocks = width, nblocks
        self._xpad = np.zeros(nblocks * width) if nblocks > 1 else None

    def block(self) -> None:
        """Build the column-blocked layout now (no-op if V already fits in L2)."""
        self._auto = False
        if self.nblocks_wanted > 1 and self.nblocks == 1:
            arrays = _column_blocks(self._P, self._width, self.nblocks_wanted)
            self._set_arrays(*arrays, self._width, self.nblocks_wanted)

    def bytes_per_matvec(self) -> int:
        """Bytes a mat-vec must move at least: P's data and indices, row pointers, x, y."""
        n, S = self.shape
        P = self._P
        return self.nnz * (P.data.itemsize + P.indices.itemsize) + (n + 1) * 4 + n * 8 + S * 8

    def _run_rows(self, r0: int, r1: int, x: np.ndarray, y: np.ndarray,
                  init: np.ndarray | None) -> None:
        yr = y[r0:r1]
        if init is None:
            yr[:] = 0.0
        else:
            yr[:] = init[r0:r1]
        n, w = self.shape[0], self.width
        for b in range(self.nblocks):  # a loop over column blocks
            lo = b * n
            ptr = self.indptr[lo + r0: lo + r1 + 1]
            xb = x[b * w:(b + 1) * w]
            if _csr_matvec is not None:
                _csr_matvec(r1 - r0, w, ptr, self.indices, self.data, xb, yr)
            else:  # pragma: no cover
                m = sp.csr_matrix((self.data, self.indices, ptr - ptr[0]), shape=(r1 - r0, w))
                yr += m @ xb

    def matvec(self, x: np.ndarray, out: np.ndarray | None = None,
               init: np.ndarray | None = None) -> np.ndarray:
        """out = P @ x, or init + P @ x when ``init`` (n,) is given, shape (n,)."""
        n, S = self.shape
        self.calls += 1
        if self._auto and self.calls > self.AUTO_BLOCK_AFTER:
            self.block()
        if out is None:
            out = np.empty(n)
        if self.nblocks > 1:
            self._xpad[:S] = x
            x = self._xpad
        else:
            x = np.ascontiguousarray(x, dtype=np.float64)
        if self.threads == 1:
            self._run_rows(0, n, x, out, init)
        else:
            futures = [_pool(self.threads).submit(self._run_rows, r0, r1, x, out, init)
                       for r0, r1 in self._rows]
            for f in futures:
                f.result()
        return out


def operator(mdp) -> SweepOperator:
    """The cached sweep operator of ``mdp`` (built on first use from its effective P)."""
    op = getattr(mdp, "_operator", None)
    if op is None:
        op = SweepOperator(mdp._P_eff)
        mdp._operator = op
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
    R = mdp._R_eff.reshape(-1)
    if not gV.any():
        flat = R.copy() if out is None else out.reshape(-1)
        if out is not None:
            np.copyto(flat, R)
    else:
        flat = operator(mdp).matvec(gV, None if out is None else out.reshape(-1), init=R)
    Q = flat.reshape(mdp.S, mdp.A)
    if mdp.has_mask:
        Q[~mdp._q_mask] = -np.inf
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
