"""Each fast path on and off, end to end, on the runs it exists for: the ratio of times.

    python benchmarks/fast_paths.py [--repeats 5] [--only hopper pendulum ...]

A fast path earns its place by what it wins on a whole run, not on its own loop. For each
run below, every repeat times the run with every fast path on ("all fast") and once with each of its
paths off alone (its reference taken instead), in a shuffled order, so that a shared
machine's load falls on all of them alike; the table shows medians over the
repeats of the wall time and of the process's CPU time, and the gain of each path: the
median time with it off over the median time with all on (1.10: the path saves 10%). The
row "all fast, again" is the same run timed as one more variant: its ratio, which should
be 1.00, shows how far the machine's noise moves a ratio. On a loaded machine the CPU
time is the figure to read (the wall time also counts the other processes' turns).

Runs (a fixed small budget each; the first update's warm-up is included in every variant):

* ``hopper``: PPO Hopper-v5, its built-in preset (one env, 2048 steps an update, normalized
  observations and rewards), 4 updates: the lean env, the one-env collector, the numpy
  actor; and the fast PPO update
  (the ``fast_update`` setting: measured, not switched here).
* ``pendulum``: PPO Pendulum-v1, its built-in preset (4 envs), 6 updates: the Pendulum
  vector env, the numpy actor.
* ``a2c-pendulum``, ``reinforce-pendulum``: A2C (16 envs, 8 updates) and REINFORCE (16
  envs, 3 updates) on Pendulum-v1, their built-in presets: the Pendulum vector env, the
  numpy actor.
* ``reinforce``: REINFORCE CartPole-v1 (the lesson's one env), 200 episodes: the one-episode
  collector, the numpy actor.
* ``ppo-cartpole``: PPO CartPole-v1, its built-in preset (8 envs), 16 updates: the numpy
  actor.
* ``dqn-cartpole``: DQN CartPole-v1, its built-in preset, 6,000 env steps (2,500 gradient
  steps of batch 64 through 256-256); ``sac-pendulum``: SAC Pendulum-v1, its preset (64-64),
  3,000 env steps; ``sac-halfcheetah``, ``td3-halfcheetah``: SAC and TD3 on HalfCheetah-v5,
  their presets (the Zoo's networks, batch 256) with learning from step 1,000, 2,000 env
  steps: the hand-written off-policy step (the ``fast_update`` setting, measured).
* ``mdp``: value iteration on a random sparse MDP (``--mdp-states`` S, default 1,000,000;
  A = 5, 20 successors per (s, a), gamma 0.95, tol 1e-6; a fresh model each time, so the
  kernel's build is counted): the sweep kernel against its reference, the plain scipy
  product. ``mdp-long``: the same model, 100 sweeps exactly (``iterations=100``), the long
  solve for which the kernel builds its column blocks.

A path is switched off by pointing its choice at its reference (``off`` below), the same
choice that ``RLF_REFERENCE=1`` makes for all of them at once.
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import random
import statistics
import subprocess
import time
from collections.abc import Callable
from unittest import mock

import _path  # noqa: F401  (before any import of mujoco: benchmarks/mujoco.py would shadow it)
import numpy as np
import scipy.sparse as sp
import torch

from rlfoundations import envs, nn, rollout
from rlfoundations.mdp import TabularMDP, value_iteration
from rlfoundations.mdp.kernel import SweepOperator
from rlfoundations.trainer import Trainer, settings_for

OFF: dict[str, Callable[[], contextlib.AbstractContextManager]] = {
    "lean env": lambda: mock.patch("rlfoundations.envs.lean.lean_spec", lambda spec: None),
    "Pendulum vector env": lambda: mock.patch.object(envs, "_native", lambda env_id: None),
    "one-env collector": lambda: mock.patch.object(
        rollout.Collector, "_one_env_steps", rollout.Collector._batched_steps),
    "one-episode collector": lambda: mock.patch.object(
        rollout.Collector, "_one_episode", rollout.Collector._batched_episodes),
    "numpy actor": lambda: mock.patch.object(nn, "NumpyActor", nn.TorchActor),
    "sweep kernel": lambda: mock.patch.object(SweepOperator, "matvec",
                                              SweepOperator.matvec_reference),
}
"""Path -> a context manager under which that path takes its reference."""


def train(algo: str, env: str, budget: dict, **extra) -> Callable[[], object]:
    def run():
        s = settings_for(algo, env=env, save=False, quiet=True, eval_every=0,
                         eval_episodes=1, seed=0, torch_threads=1, **budget, **extra)
        return Trainer(s).run()
    return run


def _random_mdp(S: int, A: int = 5, K: int = 20, gamma: float = 0.95) -> TabularMDP:
    rng = np.random.default_rng(0)
    n = S * A
    cols = np.sort(rng.integers(0, S, size=(n, K), dtype=np.int32), axis=1)
    probs = rng.random((n, K))
    probs /= probs.sum(axis=1, keepdims=True)
    P = sp.csr_matrix((probs.ravel(), cols.ravel(), np.arange(0, n * K + 1, K)),
                      shape=(n, S))
    return TabularMDP(P, rng.random((S, A)), gamma)


def solve(S: int, sweeps: int | None = None) -> Callable[[], object]:
    mdp = _random_mdp(S)

    def run():  # with_gamma: a fresh model, so a fresh kernel each time
        if sweeps is None:
            return value_iteration(mdp.with_gamma(mdp.gamma), tol=1e-6)
        return value_iteration(mdp.with_gamma(mdp.gamma), iterations=sweeps)
    return run


FAST_UPDATE = "fast update (setting)"
AGAIN = "all fast, again"
"""The same run under another name: its ratio is the noise floor of the table."""
MDP_STATES = 1_000_000
LONG_SWEEPS = 100
HOPPER_BUDGET = {"total_timesteps": 4 * 2048}
OFF_POLICY = {"dqn-cartpole": ("dqn", "CartPole-v1", {"total_timesteps": 6000}),
              "sac-pendulum": ("sac", "Pendulum-v1", {"total_timesteps": 3000}),
              "sac-halfcheetah": ("sac", "HalfCheetah-v5",
                                  {"total_timesteps": 2000, "learning_starts": 1000}),
              "td3-halfcheetah": ("td3", "HalfCheetah-v5",
                                  {"total_timesteps": 2000, "learning_starts": 1000})}
"""Runs whose one path is the fast update: (algo, env, budget)."""
SPECS = {"hopper": ("ppo", "Hopper-v5", HOPPER_BUDGET), **OFF_POLICY}
"""The runs the FAST_UPDATE variant can take again with ``fast_update=False``."""
RUNS: dict[str, tuple[Callable[[], Callable[[], object]], list[str]]] = {
    **{name: (lambda spec=spec: train(*spec), [FAST_UPDATE])
       for name, spec in OFF_POLICY.items()},
    "hopper": (lambda: train(*SPECS["hopper"]),
               ["lean env", "one-env collector", "numpy actor", FAST_UPDATE]),
    "pendulum": (lambda: train("ppo", "Pendulum-v1", {"total_timesteps": 6 * 4 * 256}),
                 ["Pendulum vector env", "numpy actor"]),
    "a2c-pendulum": (lambda: train("a2c", "Pendulum-v1", {"total_timesteps": 8 * 16 * 64}),
                     ["Pendulum vector env", "numpy actor"]),
    "reinforce-pendulum": (lambda: train("reinforce", "Pendulum-v1", {"episodes": 3 * 16}),
                           ["Pendulum vector env", "numpy actor"]),
    "reinforce": (lambda: train("reinforce", "CartPole-v1", {"episodes": 200}),
                  ["one-episode collector", "numpy actor"]),
    "ppo-cartpole": (lambda: train("ppo", "CartPole-v1", {"total_timesteps": 4 * 8 * 128}),
                     ["numpy actor"]),
    "mdp": (lambda: solve(MDP_STATES), ["sweep kernel"]),
    "mdp-long": (lambda: solve(MDP_STATES, LONG_SWEEPS), ["sweep kernel"]),
}


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def bench(name: str, repeats: int, skip: set[str], rng: random.Random
          ) -> list[tuple[str, str, float, float, float, float]]:
    make, paths = RUNS[name]
    fn = make()
    variants: dict[str, Callable[[], tuple[float, float]]] = {
        "all fast": lambda: _timed(fn), AGAIN: lambda: _timed(fn)}
    for p in paths:
        if p in skip:
            continue
        if p == FAST_UPDATE:
            slow = train(*SPECS[name], fast_update=False)
            variants[p] = lambda slow=slow: _timed(slow)
        else:
            variants[p] = lambda p=p: _off(p, fn)
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in variants}
    fn()  # warm-up: imports, first-call costs
    for _ in range(repeats):
        order = list(variants)
        rng.shuffle(order)  # no variant always first (or last) in a repeat
        for k in order:
            times[k].append(variants[k]())
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v))
           for k, v in times.items()}
    base_w, base_c = med["all fast"]
    return [(name, k, w, c, w / base_w, c / base_c) for k, (w, c) in med.items()]


def _off(path: str, fn: Callable[[], object]) -> tuple[float, float]:
    with OFF[path]():
        return _timed(fn)


def machine() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        model = next(line.split(":", 1)[1].strip() for line in out.splitlines()
                     if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        model = platform.processor() or "unknown"
    return (f"{model}; torch CPU capability {torch.backends.cpu.get_cpu_capability()}; "
            f"torch {torch.__version__}, numpy {np.__version__}; "
            f"{len(__import__('os').sched_getaffinity(0))} CPUs")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only", nargs="*", choices=sorted(RUNS), default=sorted(RUNS))
    ap.add_argument("--skip", nargs="*", default=[], choices=sorted({*OFF, FAST_UPDATE}),
                    help="paths not to time")
    ap.add_argument("--mdp-states", type=int, default=MDP_STATES)
    args = ap.parse_args(argv)
    RUNS["mdp"] = (lambda: solve(args.mdp_states), RUNS["mdp"][1])
    RUNS["mdp-long"] = (lambda: solve(args.mdp_states, LONG_SWEEPS), RUNS["mdp-long"][1])
    rng = random.Random(0)
    print(f"machine: {machine()}")
    print(f"date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
          f"repeats: {args.repeats}\n")
    print("| run | variant | wall s | CPU s | gain (wall) | gain (CPU) |")
    print("|---|---|---:|---:|---:|---:|")
    for name in args.only:
        for run, variant, w, c, gw, gc in bench(name, args.repeats, set(args.skip), rng):
            off = variant if variant in ("all fast", AGAIN) else f"{variant} off"
            print(f"| {run} | {off} | {w:.2f} | {c:.2f} | {gw:.2f} | {gc:.2f} |", flush=True)


if __name__ == "__main__":
    main()
