"""The training loop every algorithm shares: collect -> update -> log -> evaluate -> save.

An algorithm (``rlfoundations.algos.base.Algorithm``) provides ``collect(collector) ->
Batch``, ``update(batch) -> metrics``, ``finished()``, ``budget()``, ``modules()``, its
observation normalizer and its counters; everything else (seeding, envs, run directory,
progress bar, evaluation, Ctrl-C) lives here, once. ``Trainer.run`` reads as its steps:

    _open_run_dir          config.json, an old run's files removed (with overwrite)
    _train                 batch after batch, each one
      _collect_and_update    the timed part: a batch and the update on it
      _log_episodes, _log_update, then _evaluate when one is due
      _checkpoint_or_flush   between batches, where a checkpoint may be written
    _finish                the summary (marked "saving"), the log, the model, the
                           checkpoint, the summary again (complete), in that order
    _plot                  learning_curve.png

The run's torch thread count and global RNG are swapped in while it runs and the caller's
put back after it (``Trainer._torch_globals``): ``train()`` called twice in a notebook
finds torch as it left it.

Timing: ``train_wall_s`` counts collection and updates only; evaluation, logging and
file writes are excluded, so "time to solve" measures learning, not bookkeeping;
``train_cpu_s`` is the CPU time of the threads that train over the same spans, the clock to
compare on a busy machine: this thread's (the envs and torch run on it) with one torch
thread, the process's with more (torch's other threads; any waiting they spin is counted).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rlfoundations import checkpoint, reference
from rlfoundations._version import __version__
from rlfoundations.algos import ALGORITHMS, Algorithm
from rlfoundations.checkpoint import CHECKPOINT_FILE, RunRecord, Stateful
from rlfoundations.envs import allow_import as allow_env_imports
from rlfoundations.envs import check_env_id, check_trusted_env_id, make_env
from rlfoundations.evaluate import Evaluator
from rlfoundations.memory import check_training, keep_freed_memory
from rlfoundations.rollout import Batch, Collector
from rlfoundations.runs import (
    MODEL_FILE,
    ProgressLog,
    clean_json,
    fresh_dir,
    read_json,
    read_progress,
    save_modules,
    write_json,
)
from rlfoundations.settings import (
    DEFAULT_TARGETS,
    TrainSettings,
    check,
    make_settings,
    settings_class,
    type_adapter,
    validate,
)
from rlfoundations.threads import ThreadChooser

EPISODE_COLUMNS = ["kind", "env_steps", "wall_s", "episode", "return", "length"]
EVAL_COLUMNS = ["eval_mean", "eval_std"]
FLUSH_EVERY_S = 2.0


def settings_for(algo: str, **overrides) -> TrainSettings:
    """The settings of ``algo``: defaults, then the env's preset, then ``overrides``."""
    return make_settings(settings_class(algo), **overrides)


def target_for(env_id: str, target: float | None) -> float | None:
    """The solved threshold: ``target``, else the spec's reward_threshold, else ours."""
    if target is not None:
        return float(target)
    threshold = check_env_id(env_id).reward_threshold
    return float(threshold) if threshold is not None else DEFAULT_TARGETS.get(env_id)


def versions() -> dict[str, str]:
    import gymnasium

    return {"rlfoundations": __version__, "torch": torch.__version__,
            "gymnasium": gymnasium.__version__, "numpy": np.__version__,
            "python": sys.version.split()[0]}


def default_run_dir(algo: str, settings: TrainSettings) -> Path:
    """RUNS_ROOT/ALGO-ENV-sSEED-TIME, never an existing folder."""
    return fresh_dir(settings.runs_root, f"{algo}-{settings.env}-s{settings.seed}")


# Settings that a resume may change: where the run lives, how it shows and how often it
# saves, none of which changes a number of the run (the rest are the run's, and its
# checkpoint fixes them).
RESUME_MAY_CHANGE = frozenset({"run_dir", "runs_root", "save", "overwrite", "quiet",
                               "preset", "checkpoint_every_s", "checkpoint_every",
                               "tensorboard"})
# The keys of config.json besides the settings.
CONFIG_EXTRAS = frozenset({"algo", "target", "versions"})

RUN_FILES = ("config.json", "progress.csv", "summary.json", MODEL_FILE, CHECKPOINT_FILE,
             "learning_curve.png", "episode.gif")


@dataclass
class RunState:
    """The trainer's own bookkeeping (saved in checkpoints)."""

    updates: int = 0
    env_steps: int = 0  # of the batches fully processed (logged)
    train_s: float = 0.0
    train_cpu_s: float = 0.0  # CPU time over the same spans as train_s (see above)
    next_eval: int | None = None
    evaluated_at: int | None = None
    solved_at: tuple[int, float] | None = None
    last_eval: tuple[float, float] = (float("nan"), float("nan"))
    checkpoint_at: int = 0  # env_steps of the last checkpoint
    diverged_at: int | None = None
    returns: list[float] = field(default_factory=list)
    updates_by_torch_threads: dict[str, int] = field(default_factory=dict)

    def record(self, progress_rows: int, torch_rng: torch.Tensor) -> RunRecord:
        """What a checkpoint keeps of the trainer."""
        run = dataclasses.asdict(self)
        returns = run.pop("returns")  # a tensor of the checkpoint, not JSON
        return RunRecord(run, returns, progress_rows, torch_rng)

    @classmethod
    def from_record(cls, record: RunRecord, where: str | Path = "the checkpoint") -> RunState:
        """The state a checkpoint's ``record`` holds: every field of this class but the
        returns (they are a tensor of their own) and no other key, each of its type
        (pydantic, strictly: no "3" for a count, no true for a number); otherwise one
        ValueError naming ``where`` (the checkpoint file) and the key."""
        run = record.run
        if not isinstance(run, dict):
            raise ValueError(f"{where}: the trainer's state is a JSON {type(run).__name__}, "
                             "not an object")
        names = [f.name for f in dataclasses.fields(cls) if f.name != "returns"]
        unknown = sorted(set(run) - set(names))
        if unknown:
            raise ValueError(f"{where}: unknown key {unknown[0]!r} in the trainer's state "
                             f"(it holds {', '.join(names)})")
        missing = [n for n in names if n not in run]
        if missing:
            raise ValueError(f"{where}: the trainer's state has no {missing[0]!r}")
        run = dict(run)
        for key in ("solved_at", "last_eval"):  # JSON gave None for NaN
            if isinstance(run[key], list):
                run[key] = [float("nan") if x is None else x for x in run[key]]
        from pydantic import ValidationError

        try:
            text = json.dumps({**run, "returns": list(record.returns)})  # NaN as NaN
            return type_adapter(cls).validate_json(text, strict=True)
        except (TypeError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
            err = exc.errors()[0] if isinstance(exc, ValidationError) else None
            what = (f"{'.'.join(map(str, err['loc']))} is {err.get('input')!r} "
                    f"({err['msg'][:1].lower() + err['msg'][1:]})" if err else str(exc))
            raise ValueError(f"{where}: in the trainer's state, {what}") from None



class Trainer:
    """One run of the algorithm that ``settings`` belong to (their class names it).

    ``resume=True`` continues the run in ``settings.run_dir`` from its checkpoint. Building
    a trainer checks the settings (and, to resume, the checkpoint) and writes nothing;
    :meth:`run` writes the run directory. Neither leaves torch's thread count or its global
    RNG changed: the run has its own, swapped in while it trains.
    """

    # Called after every evaluation with (env_steps, evaluation mean); it may raise to stop
    # the run, which then ends as a run stopped by that exception (its summary holds the
    # error). The tuner's pruner does (rlfoundations.experiments.tune).
    on_eval: Callable[[int, float], None] | None = None

    def __init__(self, settings: TrainSettings, resume: bool = False):
        self.settings = check(settings)
        self.algo_name = self.settings.algo
        self.threads = ThreadChooser(self.settings.torch_threads)
        self.target = target_for(self.settings.env, self.settings.target)
        self._resumed = resume
        self.run_dir, self._old_files = self._check_run_dir(resume)
        self._tensorboard_class = (_tensorboard_class() if self.settings.tensorboard
                                   and self.run_dir else None)
        self.tensorboard: Any = None
        self._torch_rng = torch.Generator().manual_seed(self.settings.seed).get_state()
        with self._torch_globals():  # the networks' initialization draws from the run's RNG
            self._build(resume)
        self._started = False
        self._last_flush = self._last_checkpoint = time.perf_counter()
        self._inside_batch = False

    def _build(self, resume: bool) -> None:
        """The envs, the algorithm, the collector, the evaluator and the log (restored from
        the checkpoint with ``resume``)."""
        settings = self.settings
        self.envs = make_env(settings.env, settings.num_envs, lean=settings.lean_env)
        spec = check_env_id(settings.env)
        try:  # before the networks and buffers are allocated: what cannot fit is refused
            check_training(settings, self.envs.single_observation_space,
                           self.envs.single_action_space, spec.max_episode_steps)
        except ValueError:
            self.envs.close()
            raise
        rng = np.random.default_rng(settings.seed)
        self.agent: Algorithm = ALGORITHMS[settings.algo](
            settings, self.envs.single_observation_space, self.envs.single_action_space, rng)
        self.collector = Collector(self.envs, self.agent.actor, settings.seed,
                                   spec.max_episode_steps or 100_000,
                                   transform=self.agent.collect_transform)
        self.evaluator = Evaluator(self.agent.policy, settings.env, settings.eval_episodes,
                                   settings.seed + 10_000, lean=settings.lean_env)
        columns = EPISODE_COLUMNS + ["update", *self.agent.metrics] + EVAL_COLUMNS
        self.log = ProgressLog(self.run_dir / "progress.csv" if self.run_dir else None, columns)
        self.state = RunState(next_eval=settings.eval_every or None)
        self._last_good: dict[str, torch.Tensor] | None = None
        if resume:
            self._restore()
        self.agent.threads = self.threads
        self.threads.used = self.state.updates_by_torch_threads  # counted as it chooses

    @contextlib.contextmanager
    def _torch_globals(self) -> Iterator[None]:
        """Inside: torch's thread count and global RNG are the run's (the count outside
        updates, the run's own stream); after, even after an exception, the caller's again,
        the run's stream kept for the next time."""
        threads, rng = torch.get_num_threads(), torch.get_rng_state()
        torch.set_num_threads(self.threads.between_updates)
        torch.set_rng_state(self._torch_rng)
        try:
            yield
        finally:
            self._torch_rng = torch.get_rng_state()
            torch.set_rng_state(rng)
            torch.set_num_threads(threads)

    # ------------------------------------------------------------------ run directory
    def _check_run_dir(self, resume: bool) -> tuple[Path | None, list[str]]:
        """The run directory and the files of an old run in it that :meth:`run` removes
        (with overwrite); nothing is written yet."""
        settings = self.settings
        if not settings.save:
            if resume:
                raise ValueError("resume needs save=True: the run directory is what resumes")
            return None, []
        if settings.run_dir is not None and not settings.run_dir.strip():
            raise ValueError("run_dir is empty: give a folder, or leave it out for "
                             f"{settings.runs_root}/ALGO-ENV-sSEED-TIME")
        run_dir = (Path(settings.run_dir) if settings.run_dir
                   else default_run_dir(settings.algo, settings))
        if run_dir.exists() and not run_dir.is_dir():
            raise NotADirectoryError(f"run directory {run_dir} is a file, not a directory")
        ours = [f for f in RUN_FILES if (run_dir / f).exists()]
        if resume:
            if not (run_dir / CHECKPOINT_FILE).is_file():
                raise FileNotFoundError(f"{run_dir / CHECKPOINT_FILE} not found: the run has "
                                        "no checkpoint to resume from")
            return run_dir, []
        if ours and not settings.overwrite:
            raise ValueError(f"run directory {run_dir} already holds a run; continue it with "
                             f"`rlf train --resume {run_dir}`, replace it with --overwrite, or "
                             "choose another --run-dir")
        return run_dir, ours

    def _open_run_dir(self) -> None:
        """At the start of the run: the directory made, an old run's files removed (only
        ours, so runs never mix; with overwrite), config.json written (a resumed run keeps
        its own), TensorBoard's writer opened."""
        if self.run_dir is None:
            return
        for name in self._old_files:
            (self.run_dir / name).unlink(missing_ok=True)
        if self._old_files and (self.run_dir / "tensorboard").is_dir():
            shutil.rmtree(self.run_dir / "tensorboard")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if not self._resumed:
            write_json(self.run_dir / "config.json",
                       {"algo": self.algo_name, **dataclasses.asdict(self.settings),
                        "target": self.target, "versions": versions()})
        if self._tensorboard_class is not None:
            self.tensorboard = self._tensorboard_class(str(self.run_dir / "tensorboard"))

    # ------------------------------------------------------------------ checkpoints
    def _model(self) -> dict[str, Stateful | None]:
        """The model as saved: the networks and the observation normalizer."""
        return {**self.agent.modules(), "obs_norm": self.agent.obs_normalizer}

    def _fixed_settings(self) -> dict:
        """The settings a checkpoint fixes: all but where the run lives and how it shows."""
        values = clean_json(dataclasses.asdict(self.settings) | {"target": self.target})
        return {k: v for k, v in values.items() if k not in RESUME_MAY_CHANGE}

    def _check_fixed_settings(self, where: Path, saved: dict | None) -> None:
        """Refuse a config.json that changes a setting the checkpoint was written with (a
        seed edited to 7 would continue seed 0's random state and report seed 7)."""
        if saved is None:  # a checkpoint from before the settings were kept in it
            return
        now = self._fixed_settings()
        for key in sorted(set(saved) | set(now)):
            if saved.get(key) != now.get(key):
                raise ValueError(
                    f"{where.parent / 'config.json'}: setting {key!r} is {now.get(key)!r}, "
                    f"but {where.name} was written with {saved.get(key)!r}; a resumed run "
                    "keeps its settings (put it back, or start a new run)")

    def _checkpoint(self) -> None:
        """Write run_dir/checkpoint.safetensors: everything the run needs to continue (only
        ever at a batch boundary, where the counters, the log and the RNGs agree)."""
        self._last_good = checkpoint.state_tensors(self._model())
        self.state.checkpoint_at = self.state.env_steps
        if self.run_dir is None:
            return
        self.log.flush()
        record = self.state.record(len(self.log.rows), torch.get_rng_state())
        record.settings = self._fixed_settings()
        checkpoint.save_run(self.run_dir / CHECKPOINT_FILE, record, self.agent, self.collector,
                            self.evaluator.collector)

    def _restore(self) -> None:
        assert self.run_dir is not None
        record = checkpoint.load_run(self.run_dir / CHECKPOINT_FILE, self.agent,
                                     self.collector, self.evaluator.collector)
        where = self.run_dir / CHECKPOINT_FILE
        self._check_fixed_settings(where, record.settings)
        progress = self.run_dir / "progress.csv"
        if record.progress_rows and not progress.is_file():
            raise FileNotFoundError(f"{progress} not found: the checkpoint covers rows of it")
        rows = read_progress(self.run_dir) if record.progress_rows else []
        checkpoint.check_counters(where, record.run, record.progress_rows, rows,
                                  (self.agent.env_steps, self.agent.episodes), record.returns)
        try:
            torch.set_rng_state(record.torch_rng)
            self.state = RunState.from_record(record, where)
        except (TypeError, KeyError, RuntimeError) as exc:
            raise ValueError(f"{where}: the trainer's state is not what a checkpoint holds "
                             f"({str(exc).splitlines()[0]})") from None
        # the file may hold rows written after the checkpoint: they are done again
        self.log.rows = rows[:record.progress_rows]
        self._last_good = checkpoint.state_tensors(self._model())

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        """Train to the budget (or until solved with stop_when_solved, diverged or
        interrupted), save, and return the summary. A trainer runs once.

        Ctrl-C (SIGINT; in the main thread, where Python delivers it): the first one stops
        the training, or the plot, and the run saves what was done; one that comes while
        the envs close or the files are written, and every later one, is held until
        ``run`` returns (:class:`_CtrlC`), so that no number of them breaks the saving.
        Any of them marks the summary ``"interrupted": true``."""
        if self._started:
            raise RuntimeError("a Trainer runs once: make a new one (or resume its run)")
        self._started = True
        keep_freed_memory()  # no page faults from the steps' allocations (memory.py says why)
        with _CtrlC() as ctrl_c:
            with self._torch_globals():
                interrupted = self._train_and_close(ctrl_c)
                summary = self._finish(interrupted or ctrl_c.hits > 0)
            if self.run_dir:
                self._plot(ctrl_c)
            if ctrl_c.hits and not summary.get("interrupted"):  # it came in the save or plot
                summary["interrupted"] = True
                if self.run_dir:
                    write_json(self.run_dir / "summary.json", summary)
        return clean_json(summary)

    def _train_and_close(self, ctrl_c: _CtrlC) -> bool:
        """The run directory opened, the batches, the envs closed after them; whether a
        Ctrl-C stopped them. An exception in training (an env or a loss that raises) saves
        what was done and is raised again."""
        try:
            self._open_run_dir()
        except BaseException:
            self._close_envs()
            raise
        progress = _Progress(f"{self.algo_name} {self.settings.env}", self.agent.budget()[0],
                             quiet=self.settings.quiet)
        try:
            with ctrl_c.raising():
                self._train(progress)
        except KeyboardInterrupt:
            return True
        except Exception as exc:
            progress.close()
            self._finish(False, error=f"{type(exc).__name__}: {exc}")
            raise
        finally:
            progress.close()
            self._close_envs()
        return False

    def _close_envs(self) -> None:
        self.evaluator.close()
        self.envs.close()

    def _train(self, progress: _Progress) -> None:
        """Batch after batch to the end of the budget, a checkpoint or a flush of the log
        between them, then the final evaluation."""
        self._last_flush = self._last_checkpoint = time.perf_counter()
        if self._last_good is None:
            self._checkpoint()  # the initial state: a good model to fall back to
        while not (self.agent.finished() or self._stopped_solved()):
            with self._mid_batch():
                go_on = self._batch()
            if not go_on:
                break
            progress.update(self.agent.budget()[1:], self.state.env_steps, self.state.train_s,
                            self.state.returns, self.state.last_eval[0])
            self._checkpoint_or_flush()
        if self.state.diverged_at is None and self.state.evaluated_at != self.agent.env_steps:
            with self._mid_batch():
                self._evaluate()  # the final evaluation

    @contextlib.contextmanager
    def _mid_batch(self) -> Iterator[None]:
        """The span from a batch's start until it is logged and evaluated. An exception or a
        Ctrl-C inside it leaves ``_inside_batch`` set: the counters, the log and the RNGs
        disagree there, so no checkpoint is written after it (the last one, at a batch
        boundary, stands)."""
        self._inside_batch = True
        yield
        self._inside_batch = False

    def _batch(self) -> bool:
        """Collect, update, log and evaluate one batch; whether to go on (not when the run
        diverged, or was solved with stop_when_solved)."""
        state, start = self.state, self.agent.env_steps
        batch, metrics = self._collect_and_update()
        self._log_episodes(batch, start)
        state.env_steps = self.agent.env_steps
        if metrics is not None:
            self._log_update(metrics)
            if not self._finite(metrics):
                state.diverged_at = state.env_steps
                return False
        if self._evaluation_due():
            self._evaluate()
            return not self._stopped_solved()
        return True

    def _stopped_solved(self) -> bool:
        """Solved with stop_when_solved: the run is complete (a resumed one too)."""
        return self.settings.stop_when_solved and self.state.solved_at is not None

    def _collect_and_update(self) -> tuple[Batch, dict[str, float] | None]:
        """The batch and the update's metrics, timed into train_s and train_cpu_s; no update
        on a batch of nothing but autoreset steps (it has nothing to learn). The algorithm
        times its learning with the thread chooser (``threads.learning``)."""
        cpu_clock = time.thread_time if self.threads.max_threads == 1 else time.process_time
        wall0, cpu0 = time.perf_counter(), cpu_clock()
        batch = self.agent.collect(self.collector)
        metrics = self.agent.update(batch) if batch.num_steps else None
        self.state.train_s += time.perf_counter() - wall0
        self.state.train_cpu_s += cpu_clock() - cpu0
        return batch, metrics

    def _log_episodes(self, batch: Batch, start: int) -> None:
        """A progress row per episode the batch finished (``start``: env steps before it)."""
        state = self.state
        for r, n, end in zip(batch.episode_returns, batch.episode_lengths,
                             batch.episode_end_steps, strict=True):
            state.returns.append(r)
            self.log.add(kind="episode", env_steps=start + end, wall_s=state.train_s,
                         episode=len(state.returns), length=n, **{"return": r})
            if self.tensorboard is not None:
                self.tensorboard.add_scalar("charts/episodic_return", r, start + end)
                self.tensorboard.add_scalar("charts/episodic_length", n, start + end)

    def _log_update(self, metrics: dict[str, float]) -> None:
        state = self.state
        state.updates += 1
        self.log.add(kind="update", env_steps=state.env_steps, wall_s=state.train_s,
                     update=state.updates, **metrics)
        if self.tensorboard is not None:
            _tensorboard_update(self.tensorboard, metrics, state)

    def _evaluation_due(self) -> bool:
        """Whether an evaluation is due after this batch (the next one then scheduled)."""
        state, every = self.state, self.settings.eval_every
        if state.next_eval is None or state.env_steps < state.next_eval:
            return False
        state.next_eval += every * (1 + (state.env_steps - state.next_eval) // every)
        return True

    def _evaluate(self) -> None:
        state, agent = self.state, self.agent
        state.evaluated_at = agent.env_steps
        r = self.evaluator()
        state.last_eval = (float(r.mean()), float(r.std()))
        self.log.add(kind="eval", env_steps=agent.env_steps, wall_s=state.train_s,
                     eval_mean=state.last_eval[0], eval_std=state.last_eval[1],
                     episode=agent.episodes)  # for eval rows: the episodes done so far
        if self.tensorboard is not None:
            self.tensorboard.add_scalar("eval/mean_return", state.last_eval[0],
                                        agent.env_steps)
        if (self.target is not None and state.last_eval[0] >= self.target
                and state.solved_at is None):
            state.solved_at = (agent.env_steps, state.train_s)
        if self.on_eval is not None:
            self.on_eval(agent.env_steps, state.last_eval[0])

    def _finite(self, metrics: dict[str, float]) -> bool:
        """A non-finite loss, gradient norm or parameter means the run diverged."""
        if not (math.isfinite(metrics.get("loss", 0.0))
                and math.isfinite(metrics.get("grad_norm", 0.0))):
            return False
        return all(bool(torch.isfinite(p).all()) for m in self.agent.modules().values()
                   for p in m.parameters())

    def _checkpoint_or_flush(self) -> None:
        """Between batches: a checkpoint when one is due (every checkpoint_every updates or
        checkpoint_every_s seconds), else progress.csv after the first update and every
        FLUSH_EVERY_S seconds."""
        settings, updates, now = self.settings, self.state.updates, time.perf_counter()
        if ((settings.checkpoint_every and updates % settings.checkpoint_every == 0)
                or (settings.checkpoint_every_s
                    and now - self._last_checkpoint > settings.checkpoint_every_s)):
            self._checkpoint()
            self._last_checkpoint = self._last_flush = time.perf_counter()
        elif self.run_dir and (updates == 1 or now - self._last_flush > FLUSH_EVERY_S):
            self.log.flush()
            self._last_flush = time.perf_counter()

    def _summary(self) -> dict:
        state, settings = self.state, self.settings
        solved = state.solved_at
        return {
            "algo": self.algo_name, "env": settings.env, "seed": settings.seed,
            "episodes": len(state.returns), "env_steps": state.env_steps,
            "train_wall_s": round(state.train_s, 4), "train_cpu_s": round(state.train_cpu_s, 4),
            "solved": solved is not None,
            "solved_at_env_steps": None if solved is None else solved[0],
            "solved_at_train_wall_s": None if solved is None else round(solved[1], 4),
            "final_eval_mean": state.last_eval[0], "final_eval_std": state.last_eval[1],
            "updates_by_torch_threads": dict(sorted(state.updates_by_torch_threads.items())),
            "paths": reference.summary(),
        }

    def _finish(self, interrupted: bool, error: str | None = None) -> dict:
        """Save what the run did; the summary.

        The order: summary.json with ``"saving": true``, the log, the model, the checkpoint,
        then summary.json again without the mark. The summary goes first because a run
        must always end with one (the figures are all known before the model is written):
        it is the smallest file, so the one most likely still to fit on a disk that is
        filling up, and the one the user and a sweep read. Its mark says that the files
        after it may be missing or older (a full disk, a kill in between): a sweep reruns
        such a run, and ``resume`` continues it from its checkpoint. Reserving the space
        for a summary written last was the alternative: the blocks a deleted file frees
        are not at once free on a journaling or copy-on-write file system, so that would
        not hold everywhere. An OSError names the file it failed on (``runs.atomic_write``).
        The plot comes after (:meth:`_plot`), and may fail without losing any of them."""
        state = self.state
        summary = self._summary()
        if self.threads.note:
            summary["torch_threads_note"] = self.threads.note
        if interrupted:
            summary["interrupted"] = True
        if error is not None:
            summary["error"] = error
        if state.diverged_at is not None:
            # the model to keep is the last good checkpoint, not the non-finite one
            assert self._last_good is not None
            checkpoint.load_state_tensors(self._model(), self._last_good)
            summary |= {"diverged": True, "diverged_at_env_steps": state.diverged_at,
                        "model_from_env_steps": state.checkpoint_at}
        if self.run_dir:
            summary["run_dir"] = str(self.run_dir)
            write_json(self.run_dir / "summary.json", summary | {"saving": True})
            self.log.flush()
            save_modules(self.run_dir / MODEL_FILE, self._model())
            # a checkpoint only where the counters, the log and the RNGs agree: after a Ctrl-C
            # in the middle of a batch the last one (at a batch boundary) stands
            if state.diverged_at is None and error is None and not self._inside_batch:
                self._checkpoint()
            write_json(self.run_dir / "summary.json", summary)
        if self.tensorboard is not None:
            self.tensorboard.close()
        return summary

    def _plot(self, ctrl_c: _CtrlC) -> None:
        """learning_curve.png; a failure here (a full disk, a first Ctrl-C) costs only the
        plot, and a one-line warning says why."""
        if not self.state.returns:
            return
        try:
            with ctrl_c.raising():  # inside the try: a Ctrl-C raised here is caught here
                from rlfoundations.plots import learning_curve

                assert self.run_dir is not None
                evals = [(r["episode"], r["eval_mean"]) for r in self.log.rows
                         if r["kind"] == "eval"]
                settings = self.settings
                learning_curve(self.state.returns, self.run_dir / "learning_curve.png",
                               title=f"{self.algo_name} on {settings.env} "
                                     f"(seed {settings.seed})",
                               target=self.target, evals=evals)
        except KeyboardInterrupt:
            print("rlf: warning: learning_curve.png not written (interrupted)",
                  file=sys.stderr)
        except Exception as exc:
            print(f"rlf: warning: learning_curve.png not written "
                  f"({str(exc) or type(exc).__name__})", file=sys.stderr)


class _CtrlC:
    """The run's SIGINT handler, while :meth:`Trainer.run` runs (in the main thread only:
    Python runs signal handlers there, and only there may one be set).

    Every SIGINT is counted (``hits``). Only the first, and only inside :meth:`raising`
    (the training, the plot), raises KeyboardInterrupt, from the handler itself, which
    stops raising before it does, so no later one can land in the saving that follows.
    The others are held: the run's old handler comes back when ``run`` returns."""

    def __init__(self) -> None:
        self.hits = 0
        self._raise = False
        self._old: Any = None

    def __enter__(self) -> _CtrlC:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)

    def _handler(self, signum: int, frame: object) -> None:
        self.hits += 1
        if self._raise and self.hits == 1:
            self._raise = False
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def raising(self) -> Iterator[None]:
        """Inside: the first Ctrl-C raises KeyboardInterrupt."""
        self._raise = True
        try:
            yield
        finally:
            self._raise = False


TENSORBOARD_KEYS = {  # the names CleanRL's scripts log (Stable-Baselines3 users know them too)
    "loss": "losses/loss", "pg_loss": "losses/policy_loss", "value_loss": "losses/value_loss",
    "entropy": "losses/entropy", "approx_kl": "losses/approx_kl",
    "clip_fraction": "losses/clipfrac", "explained_variance": "losses/explained_variance",
    "grad_norm": "losses/grad_norm", "lr": "charts/learning_rate",
    "clip_range": "charts/clip_range", "epochs_run": "charts/epochs_run"}


def _tensorboard_class():
    """TensorBoard's SummaryWriter; a ValueError that says how to install it if missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ValueError("--tensorboard needs TensorBoard: pip install "
                         "'rlfoundations[tensorboard]'") from None
    return SummaryWriter


def _tensorboard_update(writer, metrics: dict[str, float], state: RunState) -> None:
    for key, value in metrics.items():
        if key in TENSORBOARD_KEYS and math.isfinite(value):
            writer.add_scalar(TENSORBOARD_KEYS[key], value, state.env_steps)
    writer.add_scalar("charts/SPS", state.env_steps / max(state.train_s, 1e-9),
                      state.env_steps)


class _Progress:
    """A rich progress bar over the algorithm's budget (episodes or env steps)."""

    def __init__(self, label: str, unit: str, quiet: bool):
        """Shown: the budget done, the mean return of the last 50 episodes, the latest
        evaluation's mean, and training throughput."""
        self.bar = None
        if quiet:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self.bar = Progress(TextColumn(label), BarColumn(bar_width=16), MofNCompleteColumn(),
                            TextColumn(unit.replace("env_", "") + " {task.fields[info]}"),
                            transient=False, console=_stderr_console())
        self.task = self.bar.add_task("train", total=None, info="")
        self.bar.start()
        self.last = 0.0

    def update(self, used_total: tuple[int, int], env_steps: int, train_s: float,
               returns: list[float], eval_mean: float) -> None:
        if self.bar is None or time.perf_counter() - self.last < 0.1:
            return
        self.last = time.perf_counter()
        mean = f"{np.mean(returns[-50:]):.4g}" if returns else "-"
        shown = "-" if eval_mean != eval_mean else f"{eval_mean:.4g}"  # NaN: none yet
        info = f"return {mean} eval {shown} {env_steps / max(train_s, 1e-9):,.0f} steps/s"
        used, total = used_total
        self.bar.update(self.task, completed=used, total=total, info=info)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def train(algo: str | TrainSettings = "reinforce", **overrides) -> dict:
    """Train ``algo`` with its settings (preset for the env, then ``overrides``), or train
    from a settings object (e.g. ``PPOSettings(env="CartPole-v1")``); the summary dict.

    Ctrl-C stops the run cleanly: what was done is saved and the summary says
    ``"interrupted": true``.
    """
    if isinstance(algo, TrainSettings):
        if overrides:
            raise TypeError("train(settings) takes no other arguments; use "
                            "dataclasses.replace(settings, ...) or train('ppo', env=...)")
        return Trainer(algo).run()
    return Trainer(settings_for(algo, **overrides)).run()


def resume(run_dir: str | Path, quiet: bool = False, allow_import: Sequence[str] = ()) -> dict:
    """Continue the run in ``run_dir`` from its checkpoint to its own budget; the summary.

    The settings are the run's config.json. The run directory ends as an uninterrupted run
    would leave it (rlfoundations.checkpoint says when that is exact). An env id of the form
    ``module:Env-v0`` in config.json imports ``module`` only if ``allow_import`` names it."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"{run_dir} is not a run directory")
    where = run_dir / "config.json"
    config = read_json(where)
    if not isinstance(config, dict):
        raise ValueError(f"{where}: expected a JSON object of settings, got a JSON "
                         f"{type(config).__name__}")
    cls = settings_class(str(config.get("algo")))
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(config) - names - CONFIG_EXTRAS)
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} for {cls.algo}; a run's "
                         "config.json holds its settings, 'algo', 'target' and 'versions'")
    allow_env_imports(list(allow_import))
    check_trusted_env_id(config.get("env", ""), where)
    values = {k: v for k, v in config.items() if k in names}
    values |= {"run_dir": str(run_dir), "save": True, "quiet": quiet, "overwrite": False}
    settings = validate(cls, values, where=str(where))
    return Trainer(settings, resume=True).run()
