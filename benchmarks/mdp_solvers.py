"""Tabular solvers: ours vs pymdptoolbox and mdpsolver on random sparse MDPs.

Random MDPs with S states, A = 5 actions and 20 successors per (s, a) drawn uniformly (fixed
seed; duplicates are summed), probabilities uniform then normalized, rewards uniform in [0, 1).
Every system gets the same arrays and the same tolerance. For each we time construction
(from those arrays, including any conversion the library's input format needs) and solve,
as medians over --reps repetitions, and report iterations and max |V - V_ref|, where V_ref
is our value iteration at tol = 1e-10 (its bound guarantees ||V_ref - V*|| <= 1e-10).

pymdptoolbox's value iteration stops on the span of V_{k+1} - V_k, so its V is not V* to the
tolerance (its policy is epsilon-optimal); its constructor is O(S^2 A) (a Python loop over
states, column by column), so at S = 20,000 it runs once (--toolbox-20k); its policy
iteration solves a dense S x S system, so it runs at S = 2,000 only.

The 1M-state case (ours only) runs in a subprocess so its peak RSS is its own, and reports
one Bellman sweep in GB/s against this machine's measured read bandwidth.

    .venv/bin/python benchmarks/mdp_solvers.py              # full run (about 10 minutes)
    .venv/bin/python benchmarks/mdp_solvers.py --no-toolbox-20k --reps 3
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp
from rich.console import Console
from rich.table import Table

from rlfoundations.mdp import TabularMDP, policy_iteration, value_iteration
from rlfoundations.mdp.bellman import bellman_backup, max_over_actions, operator
from rlfoundations.mdp.kernel import SweepOperator, num_threads

A, K, SEED = 5, 20, 0


def random_arrays(S: int, seed: int = SEED):
    """probs (S*A, K), cols (S*A, K) int32 sorted per row, R (S, A); row s*A + a."""
    rng = np.random.default_rng(seed)
    n = S * A
    cols = np.sort(rng.integers(0, S, size=(n, K), dtype=np.int32), axis=1)
    probs = rng.random((n, K))
    probs /= probs.sum(axis=1, keepdims=True)
    R = rng.random((S, A))
    return probs, cols, R


def median_time(fn, reps: int):
    times, out = [], None
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


# ------------------------------------------------------------------ systems
def ours_build(probs, cols, R, gamma):
    n = probs.shape[0]
    S = R.shape[0]
    P = sp.csr_matrix((probs.ravel(), cols.ravel(), np.arange(0, n * K + 1, K, dtype=np.int32)),
                      shape=(n, S))
    return TabularMDP(P, R, gamma)


def toolbox_build(probs, cols, R, gamma, tol, kind):
    import warnings

    import mdptoolbox.mdp as tb

    warnings.filterwarnings("ignore", module="mdptoolbox")

    S = R.shape[0]
    rows = np.repeat(np.arange(S * A), K)
    s, a = np.divmod(rows, A)
    Ps = [sp.csr_matrix((probs.ravel()[a == x], (s[a == x], cols.ravel()[a == x])),
                        shape=(S, S)) for x in range(A)]
    if kind == "vi":
        return tb.ValueIteration(Ps, R, gamma, epsilon=tol, max_iter=100_000)
    return tb.PolicyIteration(Ps, R, gamma, max_iter=1000)


def mdpsolver_build(probs, cols, R, gamma):
    import mdpsolver

    S = R.shape[0]
    m = mdpsolver.model()
    m.mdp(discount=gamma, rewards=R.tolist(), tranMatProbs=probs.reshape(S, A, K).tolist(),
          tranMatColumns=cols.reshape(S, A, K).tolist())
    return m


def mdpsolver_solve(m, algorithm, tol):
    m.solve(algorithm=algorithm, tolerance=tol, verbose=False)
    return np.asarray(m.getValueVector())


# --------------------------------------------------------------- the table
def run_size(S: int, gamma: float, tol: float, reps: int, toolbox: bool, rows: list) -> None:
    probs, cols, R = random_arrays(S)
    ref_mdp = ours_build(probs, cols, R, gamma)
    V_ref = value_iteration(ref_mdp, tol=1e-10).V

    def add(system, method, t_build, t_solve, its, V, note=""):
        err = float(np.max(np.abs(np.asarray(V) - V_ref)))
        rows.append(dict(S=S, gamma=gamma, system=system, method=method, build_s=t_build,
                         solve_s=t_solve, total_s=t_build + t_solve, iterations=its,
                         err=err, note=note))

    tb, mdp = median_time(lambda: ours_build(probs, cols, R, gamma), reps)
    for method, fn in (("VI", lambda: value_iteration(mdp, tol=tol)),
                       ("PI", lambda: policy_iteration(mdp))):
        fresh = ours_build(probs, cols, R, gamma)  # first solve builds the sweep operator
        t1 = time.perf_counter()
        first = (value_iteration if method == "VI" else policy_iteration)(
            fresh, **({"tol": tol} if method == "VI" else {}))
        t_first = time.perf_counter() - t1
        ts, res = median_time(fn, reps)
        add("rlfoundations", method, tb, max(ts, 0.0), res.iterations, res.V,
            f"first solve {t_first * 1e3:.1f} ms")
        del first
    try:
        tb_ms, m = median_time(lambda: mdpsolver_build(probs, cols, R, gamma), reps)
        for alg in ("vi", "pi", "mpi"):
            ts, V = median_time(lambda alg=alg: mdpsolver_solve(m, alg, tol), reps)
            add("mdpsolver", alg.upper(), tb_ms, ts, None, V)
    except ImportError:
        rows.append(dict(S=S, gamma=gamma, system="mdpsolver", method="-", note="not installed"))
    if toolbox:
        try:
            import mdptoolbox  # noqa: F401
        except ImportError:
            rows.append(dict(S=S, gamma=gamma, system="pymdptoolbox", note="not installed"))
            return
        kinds = ("vi", "pi") if S <= 5000 else ("vi",)
        for kind in kinds:
            r = reps if S <= 5000 else 1
            builds, solves = [], []
            for _ in range(r):  # a fresh model each time: run() leaves tuples behind
                t0 = time.perf_counter()
                model = toolbox_build(probs, cols, R, gamma, tol, kind)
                t1 = time.perf_counter()
                model.run()
                solves.append(time.perf_counter() - t1)
                builds.append(t1 - t0)
            tbuild, ts = statistics.median(builds), statistics.median(solves)
            V, its = np.asarray(model.V), model.iter
            add("pymdptoolbox", kind.upper(), tbuild, ts, its, V,
                "" if r > 1 else "one run (constructor O(S^2 A))")


def print_rows(rows, console: Console) -> None:
    t = Table(title=f"random sparse MDPs: A={A}, {K} successors per (s, a), medians")
    for c in ("S", "gamma", "system", "method", "construct", "solve", "total", "iters",
              "max|V-V_ref|", "note"):
        t.add_column(c, justify="left" if c in ("system", "method", "note") else "right")
    for r in rows:
        if "build_s" not in r:
            t.add_row(f"{r['S']:,}", f"{r['gamma']}", r["system"], r.get("method", "-"),
                      "", "", "", "", "", r["note"])
            continue
        t.add_row(f"{r['S']:,}", f"{r['gamma']}", r["system"], r["method"],
                  _t(r["build_s"]), _t(r["solve_s"]), _t(r["total_s"]),
                  "-" if r["iterations"] is None else str(r["iterations"]),
                  f"{r['err']:.1e}", r["note"])
    console.print(t)


def _t(s: float) -> str:
    return f"{s * 1e3:.1f} ms" if s < 1 else f"{s:.2f} s"


# --------------------------------------------------------- bandwidth + 1M
def read_bandwidth() -> dict:
    """Memory bandwidth of this machine, measured now: GB/s of summing a 1 GB float64 array
    (bytes read) and of copying it (bytes read + written), one thread and all threads."""
    x = np.ones(125_000_000)
    y = np.empty_like(x)
    np.copyto(y, x)
    n = num_threads()
    xs, ys = np.array_split(x, n), np.array_split(y, n)
    with ThreadPoolExecutor(n) as ex:
        read_1 = median_time(x.sum, 3)[0]
        read_n = median_time(lambda: list(ex.map(np.sum, xs)), 3)[0]
        copy_1 = median_time(lambda: np.copyto(y, x), 3)[0]
        copy_n = median_time(lambda: list(ex.map(np.copyto, ys, xs)), 3)[0]
    gb = x.nbytes / 1e9
    return {"read_1thread_GBps": gb / read_1, "read_all_GBps": gb / read_n,
            "copy_1thread_GBps": 2 * gb / copy_1, "copy_all_GBps": 2 * gb / copy_n,
            "threads": n}


def peak_rss_bytes() -> int:
    """This process's peak resident set (VmHWM; ru_maxrss would include the parent's peak,
    which Linux carries across fork + exec)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def case_1m(S: int, tol: float, reps: int) -> dict:
    out = read_bandwidth()
    probs, cols, R = random_arrays(S)
    t0 = time.perf_counter()
    mdp = ours_build(probs, cols, R, 0.9)
    out["build_s"] = time.perf_counter() - t0
    del probs, cols
    t0 = time.perf_counter()
    res = value_iteration(mdp, tol=tol)  # a fresh model: few sweeps, so no blocked copy
    out["vi_fresh_s"] = time.perf_counter() - t0
    out["vi_iterations"] = res.iterations
    out["vi_bound"] = res.bound
    V = np.random.default_rng(1).random(S)
    qbuf, Vn = np.empty(S * A), np.empty(S)
    plain = sp.csr_matrix(mdp.P)
    out["scipy_matvec_s"], _ = median_time(lambda: plain @ V, reps)
    threaded = SweepOperator(mdp.P_eff, blocked=False)
    out["threaded_matvec_s"], _ = median_time(lambda: threaded.matvec(V, qbuf), reps)
    op = operator(mdp)  # the solvers' cached operator, blocked now
    t0 = time.perf_counter()
    op.block()
    out["block_build_s"] = time.perf_counter() - t0
    op.matvec(V, qbuf)
    out["matvec_s"], _ = median_time(lambda: op.matvec(V, qbuf), reps)

    def sweep():
        Q = bellman_backup(mdp, V, out=qbuf)
        return max_over_actions(mdp, Q, out=Vn)

    out["sweep_s"], _ = median_time(sweep, reps)
    t0 = time.perf_counter()
    value_iteration(mdp, tol=tol)
    out["vi_blocked_s"] = time.perf_counter() - t0
    nnz = mdp.P.nnz
    # Bytes a sweep must move: P's data (8) and indices (4), row pointers, R, V in and out.
    out["bytes_matvec"] = op.bytes_per_matvec()
    out["bytes_sweep"] = nnz * 12 + (S * A + 1) * 4 + S * A * 8 + 2 * S * 8
    out.update(S=S, nnz=nnz, blocks=op.nblocks, threads_used=op.threads,
               peak_rss_GB=peak_rss_bytes() / 1e9)
    return out


def print_1m(d: dict, console: Console) -> None:
    t = Table(title=f"ours alone: S={d['S']:,}, A={A}, nnz={d['nnz']:,}, gamma=0.9")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    gb = lambda b, s: b / s / 1e9  # noqa: E731
    machine = max(d["read_all_GBps"], d["read_1thread_GBps"])
    copy = max(d["copy_all_GBps"], d["copy_1thread_GBps"])
    rows = [
        ("construction (TabularMDP, validation)", _t(d["build_s"])),
        ("P @ V, plain scipy CSR (1 thread)", f"{_t(d['scipy_matvec_s'])}  "
         f"({gb(d['bytes_matvec'], d['scipy_matvec_s']):.2f} GB/s)"),
        (f"P @ V, rows over {d['threads_used']} threads", f"{_t(d['threaded_matvec_s'])}  "
         f"({gb(d['bytes_matvec'], d['threaded_matvec_s']):.2f} GB/s)"),
        (f"column-blocked copy build ({d['blocks']} blocks)", _t(d["block_build_s"])),
        ("P @ V, column-blocked + threads", f"{_t(d['matvec_s'])}  "
         f"({gb(d['bytes_matvec'], d['matvec_s']):.2f} GB/s)"),
        ("Bellman sweep (backup + max), blocked", f"{_t(d['sweep_s'])}  "
         f"({gb(d['bytes_sweep'], d['sweep_s']):.2f} GB/s)"),
        ("machine bandwidth: read 1 thread / all", f"{d['read_1thread_GBps']:.1f} / "
         f"{d['read_all_GBps']:.1f} GB/s"),
        ("machine bandwidth: copy (read + write) 1 thread / all",
         f"{d['copy_1thread_GBps']:.1f} / {d['copy_all_GBps']:.1f} GB/s"),
        ("sweep / best read bandwidth", f"{gb(d['bytes_sweep'], d['sweep_s']) / machine:.0%}"),
        ("sweep / best copy bandwidth", f"{gb(d['bytes_sweep'], d['sweep_s']) / copy:.0%}"),
        (f"value iteration, fresh model (bound {d['vi_bound']:.1e})",
         f"{_t(d['vi_fresh_s'])}, {d['vi_iterations']} sweeps"),
        ("value iteration, blocked operator", _t(d["vi_blocked_s"])),
        ("peak RSS of the case (process)", f"{d['peak_rss_GB']:.2f} GB"),
    ]
    for k, v in rows:
        t.add_row(k, v)
    console.print(t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--sizes", type=int, nargs="*", default=[2_000, 20_000])
    ap.add_argument("--toolbox-20k", action=argparse.BooleanOptionalAction, default=True,
                    help="run pymdptoolbox VI once at S=20,000 (its constructor takes minutes)")
    ap.add_argument("--big", type=int, default=1_000_000, help="states of the ours-only case")
    ap.add_argument("--case-1m", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", type=str, default=None, help="also write the results here")
    args = ap.parse_args()
    if args.case_1m:
        print(json.dumps(case_1m(args.big, args.tol, args.reps)))
        return
    console = Console(width=170)
    rows: list = []
    for S in args.sizes:
        for gamma in (0.9, 0.99):
            toolbox = S <= 5000 or (args.toolbox_20k and gamma == 0.9)
            run_size(S, gamma, args.tol, args.reps, toolbox, rows)
            console.print(f"done S={S} gamma={gamma}")
    print_rows(rows, console)
    big = None
    if args.big:
        proc = subprocess.run([sys.executable, __file__, "--case-1m", "--big", str(args.big),
                               "--tol", str(args.tol), "--reps", str(args.reps)],
                              capture_output=True, text=True, check=True,
                              env=dict(os.environ))
        big = json.loads(proc.stdout.strip().splitlines()[-1])
        print_1m(big, console)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "big": big}, f, indent=1)


if __name__ == "__main__":
    main()
