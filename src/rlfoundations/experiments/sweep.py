"""Sweeps: a grid of settings x seeds, each a ``train()`` run with its own run directory.

Local by default (a process pool, one torch thread per worker); ``backend="ray"`` sends
the same jobs to a Ray cluster (``ray.init(address=...)``, or a local Ray) when one machine
is not enough. Resumable: a job whose run directory already holds a complete summary.json
is not run again, and ``sweep.json`` is rewritten (atomically) after every finished job,
so an interrupted sweep loses at most the runs in flight.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Iterable, Mapping
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from rlfoundations.runs import write_json


@dataclass
class Job:
    algo: str
    settings: dict
    label: str
    seed: int
    run_dir: str = field(default="")

    def as_kwargs(self) -> dict:
        # overwrite: a job's run directory that holds no finished run is run again
        return {**self.settings, "seed": self.seed, "run_dir": self.run_dir, "quiet": True,
                "overwrite": True}


def grid(axes: Mapping[str, Iterable]) -> list[dict]:
    """The cartesian product of the axes: {"lr": [1, 2], "gamma": [.9]} -> 2 dicts."""
    keys = list(axes)
    return [dict(zip(keys, values, strict=True))
            for values in itertools.product(*(list(axes[k]) for k in keys))]


def label_of(config: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in config.items()) or "default"


def make_jobs(algo: str, configs: list[dict], seeds: Iterable[int], out: str | Path,
              common: dict | None = None) -> list[Job]:
    out = Path(out)
    jobs = []
    for config in configs:
        label = label_of(config)
        safe = label.replace("/", "_").replace(" ", "")
        for seed in seeds:
            jobs.append(Job(algo, {**(common or {}), **config}, label, int(seed),
                            str(out / safe / f"seed{seed}")))
    return jobs


def _run_job(job: Job) -> dict:
    """One job in a worker: one torch thread, no progress bar, the summary back."""
    import torch

    from rlfoundations.trainer import train

    torch.set_num_threads(1)
    summary = train(job.algo, **job.as_kwargs())
    if summary.get("interrupted"):  # Ctrl-C stops the sweep, not just this run
        raise KeyboardInterrupt
    return {"label": job.label, "seed": job.seed, **summary}


def _done(job: Job) -> dict | None:
    """The summary of a finished earlier run of ``job``, None if there is none.

    A run made with other settings in the same folder is an error, not a result."""
    run = Path(job.run_dir)
    path = run / "summary.json"
    if not path.is_file():
        return None
    try:
        summary = json.loads(path.read_text())
        config = json.loads((run / "config.json").read_text())
    except (json.JSONDecodeError, FileNotFoundError):
        return None
    wanted = json.loads(json.dumps({k: v for k, v in job.as_kwargs().items()
                                    if k not in ("run_dir", "quiet", "overwrite")}))
    differ = sorted(k for k, v in wanted.items() if config.get(k) != v)
    if config.get("algo") != job.algo:
        differ.insert(0, "algo")
    if differ:
        raise ValueError(f"{run} holds a run with other settings ({', '.join(differ)}); "
                         "use another --out folder, or delete it to rerun")
    return None if summary.get("interrupted") else {"label": job.label, "seed": job.seed,
                                                    **summary}


def run_jobs(jobs: list[Job], out: str | Path, workers: int | None = None,
             backend: str = "local", progress: bool = True,
             ray_address: str | None = None) -> list[dict]:
    """Run ``jobs`` (skipping finished ones); their summaries, in job order."""
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    workers = max(1, os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[int, dict] = {}
    for i, job in enumerate(jobs):
        if (done := _done(job)) is not None:
            results[i] = done
    todo = [i for i in range(len(jobs)) if i not in results]

    def record(i: int, summary: dict) -> None:
        results[i] = summary
        write_json(out / "sweep.json", {"jobs": len(jobs), "finished": len(results),
                                        "results": [results[k] for k in sorted(results)]})

    bar = _bar(len(jobs), len(results), progress)
    try:
        if backend == "ray":
            _run_ray(jobs, todo, workers, record, bar, ray_address)
        elif workers == 1 or len(todo) <= 1:
            for i in todo:
                record(i, _run_job(jobs[i]))
                bar.advance()
        else:
            _run_local(jobs, todo, workers, record, bar)
    finally:
        bar.close()
    return [results[i] for i in sorted(results)]


def _run_local(jobs, todo, workers, record, bar) -> None:
    import multiprocessing as mp

    # spawn, not fork: torch and forked threads do not mix
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        pending = {pool.submit(_run_job, jobs[i]): i for i in todo}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    record(pending.pop(fut), fut.result())
                    bar.advance()
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise


def _run_ray(jobs, todo, workers, record, bar, address) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError("backend 'ray' needs Ray: pip install 'rlfoundations[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=address, num_cpus=None if address else workers,
                     include_dashboard=False, log_to_driver=False)
        except ConnectionError as exc:
            raise ValueError(f"no Ray cluster at {address!r} ({exc}); start one with "
                             "`ray start --head`, or leave out --ray-address for a local "
                             "Ray") from None
    try:
        remote = ray.remote(num_cpus=1)(_run_job)
        pending = {remote.remote(jobs[i]): i for i in todo}
        while pending:
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                record(pending.pop(ref), ray.get(ref))
                bar.advance()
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
