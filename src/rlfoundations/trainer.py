"""The training loop every algorithm shares: collect -> update -> log -> evaluate -> save.

An algorithm (``rlfoundations.algos.base.Algorithm``) provides ``collect(collector) ->
Batch``, ``update(batch) -> metrics``, ``finished()``, ``budget()``, ``modules()`` and its
counters; everything else (seeding, envs, run directory, progress bar, evaluation, Ctrl-C)
lives here, once.

Timing: ``train_wall_s`` counts collection and updates only; evaluation, logging and
file writes are excluded, so "time to solve" measures learning, not bookkeeping;
``train_cpu_s`` is the CPU time of the threads that train over the same spans, the clock to
compare on a busy machine: this thread's (the envs and torch run on it) with one torch
thread, the process's with more (torch's other threads; any waiting they spin is counted).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from rlfoundations import __version__, checkpoint
from rlfoundations.algos import ALGORITHMS, Algorithm
from rlfoundations.checkpoint import CHECKPOINT_FILE
from rlfoundations.envs import check_env_id, make_env, rng_states, set_rng_states
from rlfoundations.evaluate import Evaluator, model_extras
from rlfoundations.rollout import Collector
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


def default_run_dir(algo: str, s: TrainSettings) -> Path:
    """RUNS_ROOT/ALGO-ENV-sSEED-TIME, never an existing folder."""
    return fresh_dir(s.runs_root, f"{algo}-{s.env}-s{s.seed}")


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


class Trainer:
    """One run of the algorithm that ``settings`` belong to (their class names it).

    ``resume=True`` continues the run in ``settings.run_dir`` from its checkpoint.
    """

    def __init__(self, settings: TrainSettings, resume: bool = False):
        s = self.s = check(settings)
        algo = self.algo_name = s.algo
        self.threads = ThreadChooser(s.torch_threads)
        torch.set_num_threads(self.threads.between_updates)
        torch.manual_seed(s.seed)
        self.target = target_for(s.env, s.target)
        self.run_dir = self._prepare_run_dir(resume)
        self.envs = make_env(s.env, s.num_envs, lean=s.lean_env)
        rng = np.random.default_rng(s.seed)
        self.agent: Algorithm = ALGORITHMS[algo](
            s, self.envs.single_observation_space, self.envs.single_action_space, rng)
        spec = check_env_id(s.env)
        self.collector = Collector(self.envs, self.agent.actor, s.seed,
                                   spec.max_episode_steps or 100_000,
                                   transform=getattr(self.agent, "obs_normalizer", None))
        self.evaluator = Evaluator(self.agent.policy, s.env, s.eval_episodes, s.seed + 10_000,
                                   lean=s.lean_env)
        columns = EPISODE_COLUMNS + ["update", *self.agent.metrics] + EVAL_COLUMNS
        self.log = ProgressLog(self.run_dir / "progress.csv" if self.run_dir else None, columns)
        self.state = RunState(next_eval=s.eval_every or None)
        self._last_good: dict[str, torch.Tensor] | None = None
        self._at_boundary = True
        self.tensorboard = _tensorboard(self.run_dir) if s.tensorboard and self.run_dir else None
        if resume:
            self._restore()
        elif self.run_dir is not None:
            write_json(self.run_dir / "config.json",
                       {"algo": algo, **dataclasses.asdict(s), "target": self.target,
                        "versions": versions()})

    # ------------------------------------------------------------------ run directory
    def _prepare_run_dir(self, resume: bool) -> Path | None:
        s = self.s
        if not s.save:
            if resume:
                raise ValueError("resume needs save=True: the run directory is what resumes")
            return None
        run_dir = Path(s.run_dir) if s.run_dir else default_run_dir(s.algo, s)
        if run_dir.exists() and not run_dir.is_dir():
            raise NotADirectoryError(f"run directory {run_dir} is a file, not a directory")
        ours = [f for f in RUN_FILES if (run_dir / f).exists()]
        if resume:
            if not (run_dir / CHECKPOINT_FILE).is_file():
                raise FileNotFoundError(f"{run_dir / CHECKPOINT_FILE} not found: the run has "
                                        "no checkpoint to resume from")
        elif ours and not s.overwrite:
            raise ValueError(f"run directory {run_dir} already holds a run; continue it with "
                             f"`rlf train --resume {run_dir}`, replace it with --overwrite, or "
                             "choose another --run-dir")
        elif ours:  # overwrite: remove the old run's files (only ours), so runs never mix
            for f in ours:
                (run_dir / f).unlink()
            if (run_dir / "tensorboard").is_dir():
                shutil.rmtree(run_dir / "tensorboard")
        run_dir.mkdir(parents=True, exist_ok=True)
        return run_dir

    # ------------------------------------------------------------------ checkpoints
    def _snapshot(self) -> dict[str, torch.Tensor]:
        """The model as saved: the networks and the observation normalizer's statistics."""
        tensors = {f"{name}.{k}": v.detach().clone() for name, m in self.agent.modules().items()
                   for k, v in m.state_dict().items()}
        return tensors | model_extras(self.agent.policy)

    def _use_snapshot(self, snapshot: dict[str, torch.Tensor]) -> None:
        for name, m in self.agent.modules().items():
            prefix = f"{name}."
            m.load_state_dict({k[len(prefix):]: v for k, v in snapshot.items()
                               if k.startswith(prefix)})
        norm = getattr(self.agent.policy, "obs_normalizer", None)
        if norm is not None:
            norm.load_state_dict({k[len("obs_norm."):]: v.numpy() for k, v in snapshot.items()
                                  if k.startswith("obs_norm.")})

    def _checkpoint(self) -> None:
        """Write run_dir/checkpoint.safetensors: everything the run needs to continue (only
        ever at a batch boundary, where the counters, the log and the RNGs agree)."""
        self._last_good = self._snapshot()
        self.state.checkpoint_at = self.state.env_steps
        if self.run_dir is None:
            return
        self.log.flush()
        tensors, agent_state = self.agent.state_for_checkpoint()
        tensors["rng.torch"] = torch.get_rng_state()
        tensors["returns"] = torch.tensor(self.state.returns, dtype=torch.float64)
        run = dataclasses.asdict(self.state)
        run.pop("returns")
        state = {"agent": agent_state, "run": run, "progress_rows": len(self.log.rows),
                 "envs": rng_states(self.envs), "collector_seed": self.collector.seed,
                 "eval_envs": rng_states(self.evaluator.envs),
                 "eval_seed": self.evaluator.collector.seed}
        checkpoint.save(self.run_dir / CHECKPOINT_FILE, tensors, clean_json(state))

    def _restore(self) -> None:
        assert self.run_dir is not None
        tensors, state = checkpoint.load(self.run_dir / CHECKPOINT_FILE)
        where = self.run_dir / CHECKPOINT_FILE
        try:
            if len(state["envs"]) != len(rng_states(self.envs)):
                raise ValueError(f"it was written for {len(state['envs'])} envs")
            self.agent.load_checkpoint(tensors, state["agent"])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise ValueError(f"{where} does not match the settings in config.json "
                             f"({str(exc).splitlines()[0]})") from None
        torch.set_rng_state(tensors["rng.torch"])
        set_rng_states(self.envs, state["envs"])
        self.collector.seed = state["collector_seed"]
        set_rng_states(self.evaluator.envs, state["eval_envs"])
        self.evaluator.collector.seed = state["eval_seed"]
        run = state["run"]
        for key in ("solved_at", "last_eval"):
            if run[key] is not None:
                run[key] = tuple(float("nan") if x is None else x for x in run[key])
        self.state = RunState(**run, returns=tensors["returns"].tolist())
        if state["progress_rows"] and not (self.run_dir / "progress.csv").is_file():
            raise FileNotFoundError(f"{self.run_dir / 'progress.csv'} not found: the "
                                    "checkpoint covers rows of it")
        rows = read_progress(self.run_dir) if state["progress_rows"] else []
        # the file may hold rows written after the checkpoint: they are done again
        self.log.rows = rows[:state["progress_rows"]]
        self._last_good = self._snapshot()

    # ------------------------------------------------------------------ the loop
    def _evaluate(self) -> None:
        st, agent = self.state, self.agent
        st.evaluated_at = agent.env_steps
        r = self.evaluator()
        st.last_eval = (float(r.mean()), float(r.std()))
        self.log.add(kind="eval", env_steps=agent.env_steps, wall_s=st.train_s,
                     eval_mean=st.last_eval[0], eval_std=st.last_eval[1],
                     episode=agent.episodes)  # for eval rows: the episodes done so far
        if self.tensorboard is not None:
            self.tensorboard.add_scalar("eval/mean_return", st.last_eval[0], agent.env_steps)
        if self.target is not None and st.last_eval[0] >= self.target and st.solved_at is None:
            st.solved_at = (agent.env_steps, st.train_s)

    def _finite(self, metrics: dict[str, float]) -> bool:
        """A non-finite loss, gradient norm or parameter means the run diverged."""
        if not (math.isfinite(metrics.get("loss", 0.0))
                and math.isfinite(metrics.get("grad_norm", 0.0))):
            return False
        return all(bool(torch.isfinite(p).all()) for m in self.agent.modules().values()
                   for p in m.parameters())

    def run(self) -> dict:
        s, agent, st = self.s, self.agent, self.state
        last_flush = last_checkpoint = time.perf_counter()
        interrupted = False
        progress = _Progress(f"{self.algo_name} {s.env}", agent.budget()[0], quiet=s.quiet)
        cpu_clock = time.thread_time if self.threads.max_threads == 1 else time.process_time
        try:
            if self._last_good is None:
                self._checkpoint()  # the initial state: a good model to fall back to
            while not agent.finished():
                self._at_boundary = False  # from here until the batch is logged
                t0, c0 = time.perf_counter(), cpu_clock()
                start = agent.env_steps
                batch = agent.collect(self.collector)
                metrics = None  # a batch of nothing but autoreset steps has nothing to learn
                if batch.num_steps:
                    with self.threads.update() as n:
                        metrics = agent.update(batch)
                    used = st.updates_by_torch_threads
                    used[str(n)] = used.get(str(n), 0) + 1
                st.train_s += time.perf_counter() - t0
                st.train_cpu_s += cpu_clock() - c0
                for r, n, end in zip(batch.episode_returns, batch.episode_lengths,
                                     batch.episode_end_steps, strict=True):
                    st.returns.append(r)
                    self.log.add(kind="episode", env_steps=start + end, wall_s=st.train_s,
                                 episode=len(st.returns), length=n, **{"return": r})
                    if self.tensorboard is not None:
                        self.tensorboard.add_scalar("charts/episodic_return", r, start + end)
                        self.tensorboard.add_scalar("charts/episodic_length", n, start + end)
                st.env_steps = agent.env_steps
                if metrics is not None:
                    st.updates += 1
                    self.log.add(kind="update", env_steps=st.env_steps, wall_s=st.train_s,
                                 update=st.updates, **metrics)
                    if self.tensorboard is not None:
                        _log_update(self.tensorboard, metrics, st)
                    if not self._finite(metrics):
                        st.diverged_at = st.env_steps
                        break
                if st.next_eval is not None and st.env_steps >= st.next_eval:
                    st.next_eval += s.eval_every * (1 + (st.env_steps - st.next_eval)
                                                    // s.eval_every)
                    self._evaluate()
                    if s.stop_when_solved and st.solved_at is not None:
                        self._at_boundary = True  # logged and evaluated: a boundary
                        break
                progress.update(agent.budget()[1:], st.env_steps, st.train_s, st.returns,
                                st.last_eval[0])
                now = time.perf_counter()
                if ((s.checkpoint_every and st.updates % s.checkpoint_every == 0)
                        or (s.checkpoint_every_s and now - last_checkpoint
                            > s.checkpoint_every_s)):
                    self._checkpoint()
                    last_checkpoint = last_flush = time.perf_counter()
                elif self.run_dir and (st.updates == 1 or now - last_flush > FLUSH_EVERY_S):
                    self.log.flush()
                    last_flush = time.perf_counter()
                self._at_boundary = True
            if st.diverged_at is None and st.evaluated_at != agent.env_steps:
                self._at_boundary = False
                self._evaluate()  # the final evaluation
                self._at_boundary = True
        except KeyboardInterrupt:
            interrupted = True
        except Exception as exc:  # an env or a loss that raises: keep what was done, re-raise
            progress.close()
            with _sigint_deferred():
                self._finish(False, error=f"{type(exc).__name__}: {exc}")
            raise
        finally:
            progress.close()
            self.evaluator.close()
            self.envs.close()
        with _sigint_deferred() as hits:
            summary = self._finish(interrupted)
        if hits:
            summary["interrupted"] = True
            if self.run_dir:
                write_json(self.run_dir / "summary.json", summary)
        elif self.run_dir:
            self._plot()
        return clean_json(summary)

    def _finish(self, interrupted: bool, error: str | None = None) -> dict:
        """Save in the order that keeps the most: the log, the model, the checkpoint, then
        the summary (the plot comes after, and may fail without losing any of them)."""
        st, s = self.state, self.s
        summary: dict = {
            "algo": self.algo_name, "env": s.env, "seed": s.seed, "episodes": len(st.returns),
            "env_steps": st.env_steps, "train_wall_s": round(st.train_s, 4),
            "train_cpu_s": round(st.train_cpu_s, 4),
            "solved": st.solved_at is not None,
            "solved_at_env_steps": None if st.solved_at is None else st.solved_at[0],
            "solved_at_train_wall_s": None if st.solved_at is None else round(st.solved_at[1], 4),
            "final_eval_mean": st.last_eval[0], "final_eval_std": st.last_eval[1],
            "updates_by_torch_threads": dict(sorted(st.updates_by_torch_threads.items())),
        }
        if self.threads.note:
            summary["torch_threads_note"] = self.threads.note
        if interrupted:
            summary["interrupted"] = True
        if error is not None:
            summary["error"] = error
        if st.diverged_at is not None:
            # the model to keep is the last good checkpoint, not the non-finite one
            assert self._last_good is not None
            self._use_snapshot(self._last_good)
            summary |= {"diverged": True, "diverged_at_env_steps": st.diverged_at,
                        "model_from_env_steps": st.checkpoint_at}
        if self.run_dir:
            summary["run_dir"] = str(self.run_dir)
            self.log.flush()
            save_modules(self.run_dir / MODEL_FILE, self.agent.modules(),
                         model_extras(self.agent.policy))
            # a checkpoint only where the counters, the log and the RNGs agree: after a Ctrl-C
            # in the middle of a batch the last one (at a batch boundary) stands
            if st.diverged_at is None and error is None and self._at_boundary:
                self._checkpoint()
            write_json(self.run_dir / "summary.json", summary)
        if self.tensorboard is not None:
            self.tensorboard.close()
        return summary

    def _plot(self) -> None:
        """learning_curve.png; a failure here (a full disk, Ctrl-C) costs only the plot."""
        if not self.state.returns:
            return
        try:
            from rlfoundations.plots import learning_curve

            assert self.run_dir is not None
            evals = [(r["episode"], r["eval_mean"]) for r in self.log.rows
                     if r["kind"] == "eval"]
            learning_curve(self.state.returns, self.run_dir / "learning_curve.png",
                           title=f"{self.algo_name} on {self.s.env} (seed {self.s.seed})",
                           target=self.target, evals=evals)
        except (Exception, KeyboardInterrupt) as exc:
            print(f"rlf: warning: learning_curve.png not written ({exc or type(exc).__name__})",
                  file=sys.stderr)


@contextlib.contextmanager
def _sigint_deferred():
    """Hold Ctrl-C while the run's files are saved; the list says whether one came."""
    hits: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield hits
        return
    old = signal.signal(signal.SIGINT, lambda *_: hits.append(1))
    try:
        yield hits
    finally:
        signal.signal(signal.SIGINT, old)


TENSORBOARD_KEYS = {  # the names CleanRL's scripts log (Stable-Baselines3 users know them too)
    "loss": "losses/loss", "pg_loss": "losses/policy_loss", "value_loss": "losses/value_loss",
    "entropy": "losses/entropy", "approx_kl": "losses/approx_kl",
    "clip_fraction": "losses/clipfrac", "explained_variance": "losses/explained_variance",
    "grad_norm": "losses/grad_norm", "lr": "charts/learning_rate",
    "clip_range": "charts/clip_range", "epochs_run": "charts/epochs_run"}


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ValueError("--tensorboard needs TensorBoard: pip install "
                         "'rlfoundations[tensorboard]'") from None
    return SummaryWriter(str(run_dir / "tensorboard"))


def _log_update(writer, metrics: dict[str, float], st: RunState) -> None:
    for key, value in metrics.items():
        if key in TENSORBOARD_KEYS and math.isfinite(value):
            writer.add_scalar(TENSORBOARD_KEYS[key], value, st.env_steps)
    writer.add_scalar("charts/SPS", st.env_steps / max(st.train_s, 1e-9), st.env_steps)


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


def resume(run_dir: str | Path, quiet: bool = False) -> dict:
    """Continue the run in ``run_dir`` from its checkpoint to its own budget; the summary.

    The settings are the run's config.json. The run directory ends as an uninterrupted run
    would leave it (rlfoundations.checkpoint says when that is exact)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"{run_dir} is not a run directory")
    config = read_json(run_dir / "config.json")
    cls = settings_class(str(config.get("algo")))
    names = {f.name for f in dataclasses.fields(cls)}
    values = {k: v for k, v in config.items() if k in names}
    values |= {"run_dir": str(run_dir), "save": True, "quiet": quiet, "overwrite": False}
    settings = validate(cls, values, where=str(run_dir / "config.json"))
    return Trainer(settings, resume=True).run()
