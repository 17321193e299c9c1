"""The training loop every algorithm shares: collect -> update -> log -> evaluate -> save.

An algorithm (``rlfoundations.algos.base.Algorithm``) provides ``collect(collector) ->
Batch``, ``update(batch) -> metrics``, ``finished()``, ``budget()``, ``modules()`` and its
counters; everything else (seeding, envs, run directory, progress bar, evaluation, Ctrl-C)
lives here, once.

Timing: ``train_wall_s`` counts collection and updates only; evaluation, logging and
file writes are excluded, so "time to solve" measures learning, not bookkeeping.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

from rlfoundations import __version__
from rlfoundations.algos import ALGORITHMS, Algorithm
from rlfoundations.envs import check_env_id, make_env
from rlfoundations.evaluate import Evaluator
from rlfoundations.rollout import Collector
from rlfoundations.runs import MODEL_FILE, ProgressLog, clean_json, save_modules, write_json
from rlfoundations.settings import (
    DEFAULT_TARGETS,
    TrainSettings,
    check,
    make_settings,
    settings_class,
)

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
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(s.runs_root) / f"{algo}-{s.env}-s{s.seed}-{stamp}"
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    return path


class Trainer:
    """One run of the algorithm that ``settings`` belong to (their class names it)."""

    def __init__(self, settings: TrainSettings):
        s = self.s = check(settings)
        algo = self.algo_name = s.algo
        torch.set_num_threads(s.torch_threads)
        torch.manual_seed(s.seed)
        self.target = target_for(s.env, s.target)
        self.envs = make_env(s.env, s.num_envs)
        rng = np.random.default_rng(s.seed)
        self.agent: Algorithm = ALGORITHMS[algo](
            s, self.envs.single_observation_space, self.envs.single_action_space, rng)
        spec = check_env_id(s.env)
        self.collector = Collector(self.envs, self.agent.actor, s.seed,
                                   spec.max_episode_steps or 100_000)
        self.run_dir = None
        if s.save:
            self.run_dir = Path(s.run_dir) if s.run_dir else default_run_dir(algo, s)
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_json(self.run_dir / "config.json",
                       {"algo": algo, **dataclasses.asdict(s), "target": self.target,
                        "versions": versions()})
        columns = EPISODE_COLUMNS + ["update", *self.agent.metrics] + EVAL_COLUMNS
        self.log = ProgressLog(self.run_dir / "progress.csv" if self.run_dir else None, columns)

    def run(self) -> dict:
        s, agent = self.s, self.agent
        evaluator = Evaluator(agent.policy, s.env, s.eval_episodes, s.seed + 10_000)
        updates = env_steps = 0  # env_steps: of the batches fully processed (logged)
        train_s = 0.0
        next_eval = s.eval_every if s.eval_every else None
        solved_at: tuple[int | None, float | None] = (None, None)
        last_eval = (float("nan"), float("nan"))
        returns: list[float] = []
        last_flush = time.perf_counter()
        interrupted = False
        progress = _Progress(f"{self.algo_name} {s.env}", agent.budget()[0], quiet=s.quiet)

        evaluated_at = None

        def evaluate() -> None:
            nonlocal last_eval, solved_at, evaluated_at
            env_steps = agent.env_steps
            evaluated_at = env_steps
            r = evaluator()
            last_eval = (float(r.mean()), float(r.std()))
            self.log.add(kind="eval", env_steps=env_steps, wall_s=train_s,
                         eval_mean=last_eval[0], eval_std=last_eval[1],
                         episodes_so_far=agent.episodes)
            if self.target is not None and last_eval[0] >= self.target and solved_at[0] is None:
                solved_at = (env_steps, train_s)

        try:
            while not agent.finished():
                t0 = time.perf_counter()
                start = agent.env_steps
                batch = agent.collect(self.collector)
                # a batch of nothing but autoreset steps has nothing to learn from
                metrics = agent.update(batch) if batch.num_steps else None
                train_s += time.perf_counter() - t0
                for r, n, end in zip(batch.episode_returns, batch.episode_lengths,
                                     batch.episode_end_steps, strict=True):
                    returns.append(r)
                    self.log.add(kind="episode", env_steps=start + end, wall_s=train_s,
                                 episode=len(returns), length=n, **{"return": r})
                env_steps = agent.env_steps
                if metrics is not None:
                    updates += 1
                    self.log.add(kind="update", env_steps=env_steps, wall_s=train_s,
                                 update=updates, **metrics)
                if next_eval is not None and env_steps >= next_eval:
                    next_eval += s.eval_every * (1 + (env_steps - next_eval) // s.eval_every)
                    evaluate()
                    if s.stop_when_solved and solved_at[0] is not None:
                        break
                progress.update(agent.budget()[1:], env_steps, train_s, returns, last_eval[0])
                if self.run_dir and (updates == 1
                                     or time.perf_counter() - last_flush > FLUSH_EVERY_S):
                    self.log.flush()
                    last_flush = time.perf_counter()
            if evaluated_at != agent.env_steps:
                evaluate()  # the final evaluation
        except KeyboardInterrupt:
            interrupted = True
        finally:
            progress.close()
            evaluator.close()
            self.envs.close()
        summary = {
            "algo": self.algo_name, "env": s.env, "seed": s.seed, "episodes": len(returns),
            "env_steps": env_steps, "train_wall_s": round(train_s, 4),
            "solved": solved_at[0] is not None, "solved_at_env_steps": solved_at[0],
            "solved_at_train_wall_s": None if solved_at[1] is None else round(solved_at[1], 4),
            "final_eval_mean": last_eval[0], "final_eval_std": last_eval[1],
        }
        if interrupted:
            summary["interrupted"] = True
        if self.run_dir:
            summary["run_dir"] = str(self.run_dir)
            self._save(returns)
            write_json(self.run_dir / "summary.json", summary)
        return clean_json(summary)

    def _save(self, returns: list[float]) -> None:
        from rlfoundations.plots import learning_curve

        assert self.run_dir is not None
        self.log.flush()
        save_modules(self.run_dir / MODEL_FILE, self.agent.modules())
        if returns:
            evals = [(r["episodes_so_far"], r["eval_mean"]) for r in self.log.rows
                     if r["kind"] == "eval"]
            learning_curve(returns, self.run_dir / "learning_curve.png",
                           title=f"{self.algo_name} on {self.s.env} (seed {self.s.seed})",
                           target=self.target, evals=evals)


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
