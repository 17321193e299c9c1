"""The fast sweep kernel behind every Bellman backup: y = P @ x (+ init) for a CSR P.

``P @ V`` with P in CSR (S*A, S) is bound by the random gather of V(s') once V no longer
fits in a core's L2 cache (benchmarks/mdp_solvers.py measures it in GB/s).
:class:`SweepOperator` splits the rows over threads (scipy's CSR kernel releases the GIL, so
the threads run in parallel) and, for a large S on a long solve, splits P into column
blocks whose slice of V fits in L2 (stored as one CSR matrix with rows (block, s*A+a) and
block-local columns); each block accumulates into the same output,
out(s*A+a) += P_b(.|s,a) . V_b. Small models use a single block and a single thread.
There is no Python loop over states: the loops run over blocks and threads only.

The interface is one class with one method, ``SweepOperator(P).matvec(x, out, init)``;
its users are ``rlfoundations.mdp.bellman`` (every backup) and the iterative policy
evaluation of ``rlfoundations.mdp.solvers``.

Its reference is the plain scipy product ``init + P @ x``, which ``matvec`` runs instead
under ``RLF_REFERENCE`` (``rlfoundations.reference``, asked per call). The two agree to
rounding, not bit for bit: the kernel adds ``init`` first and then each block's terms,
the reference sums the row and then adds ``init`` (tests/test_reference_switch.py compares them).

scipy's C++ kernels (``csr_matvec``: y += A x in place, releasing the GIL; ``coo_tocsr``: a
counting sort) are private scipy API. They are imported here and only here, and each has
a public fallback (a scipy.sparse product, a csr_matrix constructor) that
tests/test_mdp_core.py runs on every test run and compares with the fast path.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

from rlfoundations.reference import forced

try:  # private scipy kernels (module docstring); None selects the public fallbacks
    from scipy.sparse._sparsetools import coo_tocsr as _coo_tocsr
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
except ImportError:  # pragma: no cover - scipy internals moved
    _csr_matvec = _coo_tocsr = None

L2_BYTES = 1 << 20  # target bytes of V per column block (half of a 2 MiB L2)
PARALLEL_NNZ = 1_000_000  # below this, one thread (two cost more than they win there)
_POOL: tuple[ThreadPoolExecutor, int] | None = None  # the pool and its size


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
    if _POOL is None or _POOL[1] < n:
        _POOL = (ThreadPoolExecutor(max_workers=n, thread_name_prefix="rlf-sweep"), n)
    return _POOL[0]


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
    if _coo_tocsr is None:  # the public fallback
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
            indptr, indices, data = _column_blocks(self._P, self._width, self.nblocks_wanted)
            self._set_arrays(indptr, indices, data, self._width, self.nblocks_wanted)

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
            else:  # the public fallback: the same rows as a CSR view, one product
                lo_k, hi_k = int(ptr[0]), int(ptr[-1])
                m = sp.csr_matrix((self.data[lo_k:hi_k], self.indices[lo_k:hi_k], ptr - lo_k),
                                  shape=(r1 - r0, w))
                yr += m @ xb

    def matvec(self, x: np.ndarray, out: np.ndarray | None = None,
               init: np.ndarray | None = None) -> np.ndarray:
        """out = P @ x, or init + P @ x when ``init`` (n,) is given, shape (n,)."""
        if forced():
            return self.matvec_reference(x, out, init)
        n, S = self.shape
        self.calls += 1
        if self._auto and self.calls > self.AUTO_BLOCK_AFTER:
            self.block()
        if out is None:
            out = np.empty(n)
        if self._xpad is not None:  # column blocks: x padded to nblocks * width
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

    def matvec_reference(self, x: np.ndarray, out: np.ndarray | None = None,
                         init: np.ndarray | None = None) -> np.ndarray:
        """``matvec`` as one public scipy product: init + P @ x, no threads, no blocks."""
        y = self._P @ np.asarray(x, dtype=np.float64)
        if init is not None:
            y += init
        if out is None:
            return y
        np.copyto(out, y)
        return out
