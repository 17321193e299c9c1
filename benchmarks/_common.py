"""Shared pieces of the learning benchmarks: the solved rule, a batched evaluation, tables.

The solved rule (the same for every system compared): after the first update whose
cumulative env steps cross each multiple of ``eval_every``, run a deterministic evaluation
of ``EVAL_EPISODES`` episodes on separate seeded envs; solved when its mean reaches the
target. Time to solve counts collection and updates only (evaluation excluded).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from rich.console import Console
from rich.table import Table

EVAL_EPISODES = 20
TARGETS = {"CartPole-v1": 475.0, "Pendulum-v1": -200.0}
ZOO_PPO_SCORE = {"Hopper-v5": 2410.0, "HalfCheetah-v5": 5819.0, "Walker2d-v5": 3479.0,
                 "Swimmer-v5": 282.0, "Ant-v5": 1327.0}
"""rl-baselines3-zoo benchmark.md, PPO at 1M steps on the v3 envs (one run each)."""
ZOO_SAC_SCORE = {"Hopper-v5": 2326.0, "HalfCheetah-v5": 9535.0, "Walker2d-v5": 3863.0}
"""rl-baselines3-zoo benchmark.md, SAC at 1M steps on the v3 envs (one run each)."""


def our_curve(run_dir: str) -> list[tuple[int, float, float]]:
    """(env steps, train wall s, eval mean) of each evaluation in a run's progress.csv."""
    import csv

    with open(Path(run_dir) / "progress.csv", newline="") as f:
        return [(int(r["env_steps"]), float(r["wall_s"]), float(r["eval_mean"]))
                for r in csv.DictReader(f) if r["kind"] == "eval"]


@dataclass
class Result:
    """One training run under the solved rule; ``time_s``/``env_steps`` are at solving, or
    the whole budget's when unsolved."""

    system: str
    env: str
    seed: int
    solved: bool
    time_s: float
    env_steps: int
    eval_mean: float
    cpu_s: float = float("nan")
    """This thread's CPU time over the same spans as ``time_s``."""


class EvalSchedule:
    """``due(env_steps)`` is True once per multiple of ``every`` crossed (the trainer's rule)."""

    def __init__(self, every: int):
        self.every, self.next = every, every

    def due(self, env_steps: int) -> bool:
        if env_steps < self.next:
            return False
        self.next += self.every * (1 + (env_steps - self.next) // self.every)
        return True


def eval_envs(env_id: str, seed: int, n: int = EVAL_EPISODES) -> gym.vector.VectorEnv:
    """``n`` envs for evaluation, reset once with ``seed`` (so env i gets a seed of its own and
    successive evaluations see fresh start states from one reproducible stream)."""
    mode = "vector_entry_point" if env_id == "CartPole-v1" else "sync"
    envs = gym.make_vec(env_id, n, vectorization_mode=mode)
    envs.reset(seed=seed)
    return envs


def evaluate(act: Callable[[np.ndarray], np.ndarray], envs: gym.vector.VectorEnv) -> np.ndarray:
    """One episode per env with the batched deterministic policy ``act(obs) -> actions``;
    the returns, (n,). Envs autoreset on the next step, so each starts a fresh episode."""
    obs, _ = envs.reset()
    n = envs.num_envs
    returns, running = np.zeros(n), np.ones(n, dtype=bool)
    while running.any():
        obs, reward, terminated, truncated, _ = envs.step(act(obs))
        returns += np.where(running, reward, 0.0)
        running &= ~(terminated | truncated)
    return returns


class Judge:
    """The solved rule around a training loop that times itself with it.

    ``start()`` starts the training clock; call ``after_update(env_steps)`` after every
    update: when an evaluation is due it stops the clock, evaluates ``act`` (batched
    deterministic policy, obs -> actions) and restarts the clock; True once solved."""

    def __init__(self, env_id: str, seed: int, act: Callable[[np.ndarray], np.ndarray],
                 every: int, target: float | None = None, episodes: int = EVAL_EPISODES):
        self.env_id, self.seed, self.act = env_id, seed, act
        self.goal = TARGETS[env_id] if target is None else target
        self.envs = eval_envs(env_id, 10_000 + seed, episodes)
        self.schedule = EvalSchedule(every)
        self.train_s, self.cpu_s, self.env_steps, self.solved = 0.0, 0.0, 0, False
        self.eval_mean = float("nan")
        self.start()

    @staticmethod
    def target(env_id: str) -> float:
        return TARGETS[env_id]

    def start(self) -> None:
        self.t0, self.c0 = time.perf_counter(), time.thread_time()

    def _stop(self) -> None:
        self.train_s += time.perf_counter() - self.t0
        self.cpu_s += time.thread_time() - self.c0

    def _judge(self) -> None:
        self.eval_mean = float(evaluate(self.act, self.envs).mean())
        self.solved = self.eval_mean >= self.goal

    def after_update(self, env_steps: int) -> bool:
        self.env_steps = env_steps
        if self.solved or not self.schedule.due(env_steps):
            return self.solved
        self._stop()
        self._judge()
        self.start()
        return self.solved

    def result(self, system: str) -> Result:
        """At solving; else at the end of the budget (call once training stopped), after
        one final evaluation (which may still solve it), as the trainer does."""
        if not self.solved:
            self._stop()
            self._judge()
            self.start()
        self.envs.close()
        return Result(system, self.env_id, self.seed, self.solved, self.train_s,
                      self.env_steps, self.eval_mean, self.cpu_s)


def median(xs) -> float:
    return float(statistics.median(xs))


def med(xs) -> float:
    """The median of the values that are not None (nan if none is)."""
    xs = [x for x in xs if x is not None]
    return float(statistics.median(xs)) if xs else float("nan")


def run_resumable(out: Path, section: str, steps: int | None, where: str,
                  runs: Iterable[tuple[str, str, int, Callable[[], dict]]]) -> list[dict]:
    """Each (system, case, seed, thunk) of ``runs`` whose result is not yet in ``out``: run,
    its result dict (``where`` names its case's key, e.g. "env") added to ``out`` at once
    (rewritten atomically), so that a stopped benchmark resumes where it was; a run that
    raises is recorded as its error and does not sink the others. Every result in ``out``
    is returned."""
    from rlfoundations.runs import write_json

    record = (json.loads(out.read_text()) if out.exists()
              else {"machine": machine(), "results": []})
    done = {(r["section"], r["system"], r[where], r["seed"], r.get("steps"))
            for r in record["results"]}
    for system, case, seed, thunk in runs:
        key = (section, system, case, seed, steps)
        if key in done:
            print(f"# {key} already in {out}: skipped", flush=True)
            continue
        t0 = time.perf_counter()
        try:
            r = thunk()
        except Exception as exc:  # one failing run does not sink the others  # noqa: BLE001
            r = {"error": f"{type(exc).__name__}: {exc}"}
        r |= {"section": section, "system": system, where: case, "seed": seed,
              "steps": steps, "elapsed_s": time.perf_counter() - t0,
              "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
        record["results"].append(r)
        write_json(out, record)
        print(json.dumps({k: v for k, v in r.items() if k != "curve"}), flush=True)
    return record["results"]


def print_table(title: str, systems: dict[str, list[Result]], baseline: str,
                ratio_label: str) -> None:
    """Rows: systems; columns: per-seed time and steps to solve, medians, solved, and the
    ratio median(baseline) / median(system) of time to solve. Unsolved cells are marked *."""
    seeds = [r.seed for r in systems[baseline]]
    table = Table(title=title, title_justify="left", caption="* unsolved: time and steps of "
                  "the whole budget", caption_justify="left")
    table.add_column("system")
    for s in seeds:
        table.add_column(f"seed {s}\ns / steps", justify="right")
    for col in ("median s", "worst s", "median steps", "worst steps", "solved", ratio_label):
        table.add_column(col, justify="right")
    base = median(r.time_s for r in systems[baseline])
    for name, rs in systems.items():
        cells = [f"{r.time_s:.2f} / {r.env_steps / 1000:.1f}k" + ("" if r.solved else "*")
                 for r in rs]
        t = median(r.time_s for r in rs)
        table.add_row(name, *cells, f"{t:.2f}", f"{max(r.time_s for r in rs):.2f}",
                      f"{median(r.env_steps for r in rs) / 1000:.1f}k",
                      f"{max(r.env_steps for r in rs) / 1000:.1f}k",
                      f"{sum(r.solved for r in rs)}/{len(rs)}", f"{base / t:.1f}x")
    Console(width=200).print(table)


def machine() -> dict[str, str]:
    """CPU model and core count, library versions, date."""
    import torch

    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        cpu = next(line.split(":", 1)[1].strip() for line in lscpu.splitlines()
                   if line.startswith("Model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or platform.machine()
    info = {"cpu": cpu, "cores": str(len(os.sched_getaffinity(0))),
            "python": platform.python_version(), "torch": torch.__version__,
            "gymnasium": gym.__version__, "numpy": np.__version__,
            "date": time.strftime("%Y-%m-%d %H:%M")}
    from importlib.metadata import PackageNotFoundError, version

    for package in ("stable_baselines3", "mujoco"):  # the versions without importing them
        try:
            info[package] = version(package.replace("_", "-"))
        except PackageNotFoundError:
            pass
    return info


def dump_json(path: str | None, info: dict, results: list[Result], **extra) -> None:
    if path:
        Path(path).write_text(json.dumps({"machine": info, **extra,
                                          "results": [asdict(r) for r in results]}, indent=2))
