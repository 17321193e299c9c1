"""Sweeps: a grid of settings x seeds, each a ``train()`` run with its own run directory.

Local by default (worker processes, one torch thread each); ``backend="ray"`` sends the same
jobs to a Ray cluster (``ray.init(address=...)``, or a local Ray of its own) when one machine
is not enough.

What a sweep promises (docs/reliability.md lists the faults it is tested against):

* A trial that raises is recorded, not fatal: status ``"failed"``, the error in one line,
  the traceback in ``traceback.txt`` in its run directory; the other trials run. A worker
  process that dies (a segfault, the OOM killer) is restarted and its job retried, up to
  ``MAX_TRIES`` times, then recorded as failed the same way. What a trial prints to stderr
  (a plot it could not write) is kept in its result's ``warnings``, not printed among the
  sweep's own lines.
* An error of the sweep itself (sweep.json on a full disk) ends it at once, as one line:
  the running jobs get SIGTERM, save what they did, and their workers exit quietly.
* Resumable: a job whose run directory holds a complete summary.json is not run again, so a
  rerun retries only what failed or did not finish; ``sweep.json`` is rewritten
  (atomically) after every finished job.
* Ctrl-C: no new job starts; running jobs get the interrupt, save what they did (their
  summary says ``"interrupted": true``) and the sweep raises KeyboardInterrupt.
* Workers end when their parent does (Linux: PR_SET_PDEATHSIG; elsewhere a watchdog thread).
* Ray: each task trains into a temporary folder on its node and sends the files back, so
  every run lands under the driver's ``out`` whatever node ran it (no shared file system
  needed; see docs/reliability.md for why this and not Ray Tune's storage).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from rlfoundations.runs import atomic_write, write_json

MAX_TRIES = 3  # runs of a job whose worker died, before it is recorded as failed
GRACE_S = 60.0  # how long an interrupted sweep waits for its running jobs to save
STOP_S = 15.0  # how long the workers get to exit at the end (a busy one saves first)
POLL_S = 0.5  # the longest the sweep waits on its workers before it looks for a Ctrl-C
TRACEBACK_FILE = "traceback.txt"
MAX_WARNINGS = 20  # lines a trial printed to stderr, kept in its result
RESERVED = ("seed", "run_dir", "quiet", "save")  # set by the sweep itself, per job
# a summary.json with one of these is not a finished run ("saving": its last files may be
# missing, e.g. on a full disk; see Trainer._finish)
UNFINISHED = ("interrupted", "error", "saving")


@dataclass
class Job:
    algo: str
    settings: dict
    label: str
    seed: int
    run_dir: str = field(default="")
    # called by the trainer after each evaluation (Trainer.on_eval); picklable, as a job
    # travels to a worker process or a Ray task; the tuner's pruner
    on_eval: Any = None

    def as_kwargs(self) -> dict:
        # overwrite: a job's run directory that holds no finished run is run again
        return {**self.settings, "seed": self.seed, "run_dir": self.run_dir, "quiet": True,
                "overwrite": True}


def grid(axes: Mapping[str, Iterable]) -> list[dict]:
    """The cartesian product of the axes: {"lr": [1, 2], "gamma": [.9]} -> 2 dicts.

    Two equal values on one axis (0.001 and 1e-3) would be two grid points writing the same
    run directories: a ValueError names them."""
    keys = list(axes)
    for k in keys:
        seen: dict[str, Any] = {}
        for v in axes[k]:
            key = json.dumps(v, sort_keys=True)  # true and 1 differ; 0.001 and 1e-3 do not
            if key in seen:
                raise ValueError(f"--grid {k}: {seen[key]!r} and {v!r} are the same value; "
                                 "give each value once")
            seen[key] = v
    return [dict(zip(keys, values, strict=True))
            for values in itertools.product(*(list(axes[k]) for k in keys))]


def label_of(config: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in config.items()) or "default"


def make_jobs(algo: str, configs: list[dict], seeds: Iterable[int], out: str | Path,
              common: dict | None = None) -> list[Job]:
    out = Path(out)
    common = common or {}
    for name in RESERVED:
        if name in common or any(name in c for c in configs):
            raise ValueError(f"setting {name!r} cannot be swept or set: the sweep sets it "
                             "for each job (seeds: --seeds N runs seeds 0..N-1)")
    for c in configs:
        both = sorted(set(c) & set(common))
        if both:
            raise ValueError(f"setting {both[0]!r} is both a --grid axis and a --set value; "
                             "give it once")
    jobs: list[Job] = []
    dirs: dict[str, str] = {}
    for config in configs:
        label = label_of(config)
        safe = label.replace("/", "_").replace(" ", "")
        for seed in seeds:
            run_dir = str(out / safe / f"seed{seed}")
            if run_dir in dirs:
                raise ValueError(f"grid points {dirs[run_dir]!r} and {label!r} would write the "
                                 f"same run directory {run_dir}")
            dirs[run_dir] = label
            jobs.append(Job(algo, {**common, **config}, label, int(seed), run_dir))
    return jobs


def status_of(result: dict) -> str:
    """ok, diverged, failed or interrupted."""
    if "status" in result:
        return str(result["status"])
    if result.get("interrupted"):
        return "interrupted"
    return "diverged" if result.get("diverged") else "ok"


def _failed(job: Job, error: str, tb: str | None = None) -> dict:
    """The result of a job that did not finish, its traceback (if any) in its run dir."""
    if tb is not None:
        try:
            atomic_write(Path(job.run_dir) / TRACEBACK_FILE, tb)
        except OSError:
            pass  # the error itself still reaches sweep.json and the table
    return {"label": job.label, "seed": job.seed, "status": "failed", "error": error,
            "run_dir": job.run_dir}


def _run_job(job: Job, run_dir: str | None = None) -> dict:
    """One job: its summary (with ``status``), or a failed result. Never raises Exception.

    ``run_dir``: train there instead of ``job.run_dir`` (a Ray task's temporary folder)."""
    from rlfoundations.checkpoint import CHECKPOINT_FILE
    from rlfoundations.trainer import Trainer, resume, settings_for, train

    where = Job(job.algo, job.settings, job.label, job.seed, run_dir or job.run_dir,
                job.on_eval)
    Path(where.run_dir, TRACEBACK_FILE).unlink(missing_ok=True)  # from a failed earlier try
    # _done() has checked that whatever is in the folder is this job's own unfinished run:
    # with a checkpoint it continues from there, else it starts over.
    kwargs = where.as_kwargs()  # overwrite=True among them
    # one torch thread a job (the sweep runs one per core) unless the sweep's settings say
    kwargs.setdefault("torch_threads", 1)
    folder = Path(where.run_dir)
    printed = io.StringIO()
    try:
        with contextlib.redirect_stderr(printed):
            if (folder / CHECKPOINT_FILE).is_file() and (folder / "config.json").is_file():
                env = str(job.settings.get("env", ""))
                if ":" in env:  # the sweep's own settings name it: the user's, not the file's
                    from rlfoundations.envs import allow_import

                    allow_import([env.partition(":")[0]])
                summary = resume(folder, quiet=True)
            elif job.on_eval is not None:
                trainer = Trainer(settings_for(job.algo, **kwargs))
                trainer.on_eval = job.on_eval
                summary = trainer.run()
            else:
                summary = train(job.algo, **kwargs)
    except KeyboardInterrupt:
        return {"label": job.label, "seed": job.seed, "status": "interrupted",
                "run_dir": where.run_dir}
    except Exception as exc:  # a trial's failure is a result of the sweep, not its end
        return _failed(where, f"{type(exc).__name__}: {exc}", traceback.format_exc())
    result = {"label": job.label, "seed": job.seed, **summary}
    result["status"] = status_of(result)
    warnings = [line for line in printed.getvalue().splitlines() if line.strip()]
    if warnings:  # e.g. "rlf: warning: learning_curve.png not written (...)"
        result["warnings"] = warnings[:MAX_WARNINGS]
    return result


def _done(job: Job) -> dict | None:
    """The summary of a finished earlier run of ``job``, None if there is none.

    A run made with other settings in the same folder is an error, not a result."""
    run = Path(job.run_dir)
    if run.exists() and not run.is_dir():
        raise ValueError(f"{run} is a file, not a run directory; use another --out folder")
    path = run / "summary.json"
    config_path = run / "config.json"
    try:
        config = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, FileNotFoundError, NotADirectoryError):
        return None
    wanted = json.loads(json.dumps({k: v for k, v in job.as_kwargs().items()
                                    if k not in ("run_dir", "quiet", "overwrite")}))
    differ = sorted(k for k, v in wanted.items() if config.get(k) != v)
    if config.get("algo") != job.algo:
        differ.insert(0, "algo")
    if differ:
        raise ValueError(f"{run} holds a run with other settings ({', '.join(differ)}); "
                         "use another --out folder, or delete it to rerun")
    try:
        summary = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, FileNotFoundError):
        return None
    if not isinstance(summary, dict) or any(summary.get(k) for k in UNFINISHED):
        return None
    result = {"label": job.label, "seed": job.seed, **summary}
    result["status"] = status_of(result)
    return result


Record = Callable[[int, dict], None]


class JobSource(Protocol):
    """Jobs made while the others run (the tuner's trials): ``more()`` is asked whenever a
    worker is free and the queue is empty (an empty list: none now), ``done`` gets every
    finished job's result; the run ends when nothing runs and ``more()`` has none."""

    def more(self) -> list[Job]: ...

    def done(self, job: Job, result: dict) -> None: ...


def run_jobs(jobs: list[Job], out: str | Path, workers: int | None = None,
             backend: str = "local", progress: bool = True,
             ray_address: str | None = None, source: JobSource | None = None,
             total: int | None = None) -> list[dict]:
    """Run ``jobs`` (skipping finished ones), then those ``source`` makes; their results, in
    job order (``total``: the number of jobs the progress bar expects).

    Each result has ``status``: ok, diverged (a finished run whose loss went non-finite),
    failed (``error``; the traceback in the run dir) or interrupted. Ctrl-C raises
    KeyboardInterrupt once the running jobs have saved (sweep.json holds them)."""
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    workers = max(1, os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if backend == "ray" and ray_address:
        check_ray_address(ray_address)  # before anything else: Ray would wait for minutes
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    results: dict[int, dict] = {}
    for i, job in enumerate(jobs):
        if (done := _done(job)) is not None:
            results[i] = done
    todo = [i for i in range(len(jobs)) if i not in results]
    out.mkdir(parents=True, exist_ok=True)

    def record(i: int, result: dict) -> None:
        results[i] = result
        if source is not None:
            source.done(jobs[i], result)
        finished = [r for r in results.values() if status_of(r) in ("ok", "diverged")]
        write_json(out / "sweep.json", {
            "jobs": len(jobs), "finished": len(finished),
            "failed": sum(status_of(r) == "failed" for r in results.values()),
            "results": [results[k] for k in sorted(results)]})

    bar = _bar(total or len(jobs), len(results), progress)
    try:
        if backend == "ray":
            _run_ray(jobs, todo, workers, record, bar, ray_address, source)
        else:
            _run_local(jobs, todo, workers, record, bar, source)
    finally:
        bar.close()
    return [results[i] for i in sorted(results)]


# ----------------------------------------------------------------------- local workers
def _die_with_parent(parent: int) -> None:
    """Get SIGTERM when the parent process ends (it then saves what it did, and exits)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    def watch() -> None:  # also the fallback where prctl is missing
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:  # died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def _interrupt_once(signum, frame) -> None:
    """First SIGINT/SIGTERM: KeyboardInterrupt (the run saves); later ones are ignored, so
    a second Ctrl-C cannot break the saving."""
    _ignore_interrupts()
    raise KeyboardInterrupt


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _worker_main(conn, parent: int) -> None:
    """A worker process: jobs in through ``conn``, results out, until None or an interrupt.

    Once it leaves the loop the process is ending: SIGINT and SIGTERM are ignored from then
    on, so that one arriving while the interpreter shuts down (the parent's stop, or its
    death) cannot raise KeyboardInterrupt inside an atexit callback and print its traceback."""
    signal.signal(signal.SIGINT, _interrupt_once)
    signal.signal(signal.SIGTERM, _interrupt_once)
    try:
        _die_with_parent(parent)
        while True:
            job = conn.recv()
            if job is None:
                return
            result = _run_job(job)
            conn.send(result)
            if result["status"] == "interrupted":
                return
    except (KeyboardInterrupt, EOFError, OSError):
        return
    finally:
        _ignore_interrupts()


class _Worker:
    def __init__(self, ctx) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid()), daemon=True)
        self.proc.start()
        child.close()
        self.job: int | None = None

    def ask_to_stop(self) -> None:
        """An idle worker is told to exit; a busy one gets SIGTERM: it saves, then exits."""
        if not self.proc.is_alive():
            return
        if self.job is None:
            try:
                self.conn.send(None)
                return
            except OSError:
                pass
        self.proc.terminate()

    def stop(self, timeout: float) -> None:
        self.ask_to_stop()
        self.join(timeout)

    def join(self, timeout: float) -> None:
        """Wait up to ``timeout`` seconds for the worker to exit, then kill it."""
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.conn.close()


def _run_local(jobs: list[Job], todo: list[int], workers: int, record: Record, bar,
               source: JobSource | None = None) -> None:
    pool = _LocalPool(jobs, todo, workers, record, bar, source)
    try:
        pool.run()
    except KeyboardInterrupt:
        pool.drain()
        raise
    finally:
        pool.close()


class _LocalPool:
    """Worker processes running the jobs ``todo``: hand out the queue, collect results,
    retry the job of a worker that died (up to ``MAX_TRIES`` runs), drain on Ctrl-C."""

    def __init__(self, jobs: list[Job], todo: list[int], workers: int, record: Record,
                 bar, source: JobSource | None = None) -> None:
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")  # spawn, not fork: torch and forked threads do not mix
        self.jobs, self.workers, self.record, self.bar = jobs, workers, record, bar
        self.queue, self.tries = deque(todo), dict.fromkeys(todo, 0)
        self.pool: list[_Worker] = []
        self.source = source

    def busy(self) -> list[_Worker]:
        return [w for w in self.pool if w.job is not None]

    def run(self) -> None:
        self.hand_out()
        while self.queue or self.busy():
            # A timeout, so that a Ctrl-C is seen even when the kernel hands the SIGINT to
            # another thread (rich's, torch's): Python then only flags the main thread, which
            # would sleep on in the poll until a job ended.
            for w in self.ready(timeout=POLL_S):
                try:
                    result = w.conn.recv()
                except (EOFError, OSError):  # it died: not an error of the sweep's own
                    self.retry(w)
                    continue
                self.finish(w, result)  # may raise: sweep.json on a full disk
            self.hand_out()

    def hand_out(self) -> None:
        """Queued jobs to idle workers (new ones when none is idle), ``workers`` at a time."""
        self.pool[:] = [w for w in self.pool if w.proc.is_alive() or w.job is not None]
        while len(self.busy()) < self.workers:
            if not self.queue and self.source is not None:
                self.queue.extend(_add(self.jobs, self.source.more(), self.tries))
            if not self.queue:
                break
            idle = [w for w in self.pool if w.job is None]
            w = idle[0] if idle else _Worker(self.ctx)
            if not idle:
                self.pool.append(w)
            w.job = self.queue.popleft()
            try:
                w.conn.send(self.jobs[w.job])
            except OSError:  # it died between two jobs: the job waits for another worker
                self.queue.appendleft(w.job)
                w.job = None
                self.pool.remove(w)
                w.stop(0)

    def ready(self, timeout: float) -> list[_Worker]:
        """The busy workers that sent a result or died, waiting up to ``timeout`` seconds."""
        from multiprocessing.connection import wait

        busy = self.busy()
        ready = wait([x for w in busy for x in (w.conn, w.proc.sentinel)], timeout=timeout)
        return [w for w in busy if w.conn in ready or w.proc.sentinel in ready]

    def finish(self, w: _Worker, result: dict) -> None:
        assert w.job is not None
        i, w.job = w.job, None  # idle from here, even if the record fails
        self.record(i, result)
        self.bar.advance()

    def retry(self, w: _Worker) -> None:
        """``w`` died running its job: the job goes back to the front of the queue, or is
        recorded as failed after ``MAX_TRIES`` runs."""
        w.proc.join(5.0)
        assert w.job is not None
        i, w.job = w.job, None
        self.pool.remove(w)
        w.stop(0)
        self.tries[i] += 1
        if self.tries[i] >= MAX_TRIES:
            self.record(i, _failed(self.jobs[i], f"the worker process died {self.tries[i]} "
                                   f"times running this job (last exit code {w.proc.exitcode})"))
            self.bar.advance()
        else:
            self.queue.appendleft(i)

    def drain(self) -> None:
        """After a Ctrl-C: no new job starts. The running ones get SIGINT (a terminal's Ctrl-C
        has sent it already; their handler ignores the second), save, and send their results,
        for up to ``GRACE_S`` seconds."""
        for w in self.busy():
            if w.proc.is_alive() and w.proc.pid is not None:
                os.kill(w.proc.pid, signal.SIGINT)
        deadline = time.monotonic() + GRACE_S
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # let them finish saving
        try:
            while self.busy() and time.monotonic() < deadline:
                for w in self.ready(timeout=deadline - time.monotonic()):
                    try:
                        result = w.conn.recv()
                    except (EOFError, OSError):
                        w.job = None
                        continue
                    self.finish(w, result)
        finally:
            signal.signal(signal.SIGINT, old)

    def close(self) -> None:
        """Every worker ends: idle ones are told to, busy ones (left by an error of the
        sweep, or after the grace of a Ctrl-C) get SIGTERM, all at once; any still alive
        after STOP_S seconds is killed."""
        for w in self.pool:
            w.ask_to_stop()
        deadline = time.monotonic() + STOP_S
        for w in self.pool:
            w.join(max(0.0, deadline - time.monotonic()))


def _add(jobs: list[Job], new: list[Job], tries: dict[int, int]) -> list[int]:
    """Append ``new`` to ``jobs``; their indices."""
    jobs.extend(new)
    added = list(range(len(jobs) - len(new), len(jobs)))
    tries.update(dict.fromkeys(added, 0))
    return added


# ------------------------------------------------------------------------------- Ray
def _run_remote(job: Job) -> dict:
    """A Ray task: train into a temporary folder of this node, send the files back."""
    import shutil
    import tempfile

    tmp = tempfile.mkdtemp(prefix="rlf-job-")
    try:
        result = _run_job(job, run_dir=tmp)
        files = {}
        for path in sorted(Path(tmp).rglob("*")):
            if path.is_file() and not path.name.startswith("."):
                files[str(path.relative_to(tmp))] = path.read_bytes()
        result["files"] = files
        return result
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _land(job: Job, result: dict) -> dict:
    """Write a Ray task's files under the job's run directory on the driver (summary.json
    last, so a folder with a summary is complete); paths inside point there."""
    files: dict[str, bytes] = result.pop("files", {})
    run = Path(job.run_dir)
    (run / TRACEBACK_FILE).unlink(missing_ok=True)
    for name in ("config.json", "summary.json"):
        if name in files:
            try:
                doc = json.loads(files[name])
                if isinstance(doc, dict) and "run_dir" in doc:
                    doc["run_dir"] = job.run_dir
                    files[name] = (json.dumps(doc, indent=2) + "\n").encode()
            except ValueError:
                pass
    for name in sorted(files, key=lambda n: n == "summary.json"):
        atomic_write(run / name, files[name])
    result["run_dir"] = job.run_dir
    return result


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Fail fast on a HOST:PORT nobody listens on (Ray itself would wait for minutes)."""
    if address in ("auto", "local") or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"--ray-address {address!r}: expected HOST:PORT, 'auto' or "
                         "ray://HOST:PORT")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ValueError(f"no Ray cluster at {address} ({exc.strerror or exc}); start one "
                         "with `ray start --head`, or leave out --ray-address for a local "
                         "Ray") from None


def _run_ray(jobs: list[Job], todo: list[int], workers: int, record: Record, bar,
             address: str | None, source: JobSource | None = None) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError("backend 'ray' needs Ray: pip install 'rlfoundations[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        try:
            if address:  # an existing cluster: its own resources, none may be given
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            else:  # a new local Ray, even when a cluster is running on this machine
                ray.init(address="local", num_cpus=workers, include_dashboard=False,
                         log_to_driver=False)
        except ConnectionError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise ValueError(f"no Ray cluster at {address!r} ({first}); start one with "
                             "`ray start --head`, or leave out --ray-address for a local "
                             "Ray") from None
    try:
        # max_retries: Ray reruns a task whose worker died; after that it is a failure
        remote = ray.remote(num_cpus=1, max_retries=MAX_TRIES - 1)(_run_remote)
        pending = {remote.remote(jobs[i]): i for i in todo}

        def top_up() -> None:  # a source's jobs, one worker's worth at a time
            while source is not None and len(pending) < workers:
                new = _add(jobs, source.more(), {})
                if not new:
                    return
                pending.update({remote.remote(jobs[i]): i for i in new})

        top_up()
        try:
            while pending:
                # a timeout for the same reason as the local loop's (Ray's threads)
                finished, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
                for ref in finished:
                    i = pending.pop(ref)
                    try:
                        result = _land(jobs[i], ray.get(ref))
                    except ray.exceptions.RayError as exc:
                        text = str(exc).strip().splitlines()
                        result = _failed(jobs[i], f"{type(exc).__name__}: "
                                         f"{text[0] if text else ''}", str(exc))
                    record(i, result)
                    bar.advance()
                top_up()
        except KeyboardInterrupt:
            for ref in pending:  # no new job starts; running ones get KeyboardInterrupt
                ray.cancel(ref)
            raise
    finally:
        if started_here:
            ray.shutdown()


class _bar:
    def __init__(self, total: int, done: int, show: bool):
        self.p = None
        if show:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self.p = Progress(TextColumn("runs"), BarColumn(), MofNCompleteColumn(),
                              TimeElapsedColumn(), console=Console(stderr=True))
            self.task = self.p.add_task("runs", total=total, completed=done)
            self.p.start()

    def advance(self) -> None:
        if self.p:
            self.p.advance(self.task)

    def close(self) -> None:
        if self.p:
            self.p.stop()
