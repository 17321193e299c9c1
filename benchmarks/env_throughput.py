"""Env steps per second: SyncVectorEnv(Pendulum-v1) vs PendulumVectorEnv, CartPoleVectorEnv too.

    python benchmarks/env_throughput.py [--num-envs 1 4 16 64] [--repeats 5] [--seconds 0.3]

Each system is stepped with pre-drawn random actions (sampled from its action space before the
clock starts, so the figure is the env alone), for about ``--seconds`` per repeat after a short
warm-up; every repeat resets with a new seed. Steps/s counts env steps (step calls x num_envs),
autoreset steps included. The table shows the median over repeats, systems side by side.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from rlfoundations.envs.pendulum import PendulumVectorEnv

N_ACTION_BATCHES = 256


def sync_pendulum(n: int) -> VectorEnv:
    return gym.vector.SyncVectorEnv(
        [lambda: gym.make("Pendulum-v1")] * n, autoreset_mode=AutoresetMode.NEXT_STEP
    )


def cartpole_native(n: int) -> VectorEnv:
    return gym.make_vec("CartPole-v1", n, vectorization_mode="vector_entry_point")


SYSTEMS: dict[str, Callable[[int], VectorEnv]] = {
    "SyncVectorEnv(Pendulum-v1)": sync_pendulum,
    "PendulumVectorEnv": PendulumVectorEnv,
    "CartPoleVectorEnv (reference)": cartpole_native,
}


def steps_per_second(make: Callable[[int], VectorEnv], n: int, seed: int, seconds: float) -> float:
    env = make(n)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(N_ACTION_BATCHES)]
    for k in range(50):  # warm-up
        env.step(actions[k % N_ACTION_BATCHES])
    calls, start = 0, time.perf_counter()
    deadline = start + seconds
    while True:
        for k in range(100):
            env.step(actions[(calls + k) % N_ACTION_BATCHES])
        calls += 100
        now = time.perf_counter()
        if now >= deadline:
            break
    env.close()
    return calls * n / (now - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=0.3, help="per repeat and system")
    args = parser.parse_args()

    print(
        f"# {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
        f"numpy {np.__version__}, gymnasium {gym.__version__}; "
        f"median env steps/s over {args.repeats} repeats"
    )
    names = list(SYSTEMS)
    header = f"{'num_envs':>8} | " + " | ".join(f"{name:>29}" for name in names)
    header += " | Pendulum speed-up"
    print(header)
    print("-" * len(header))
    for n in args.num_envs:
        medians = {}
        for name, make in SYSTEMS.items():
            medians[name] = float(
                np.median(
                    [steps_per_second(make, n, seed, args.seconds) for seed in range(args.repeats)]
                )
            )
        speedup = medians["PendulumVectorEnv"] / medians["SyncVectorEnv(Pendulum-v1)"]
        row = f"{n:>8} | " + " | ".join(f"{medians[name]:>29,.0f}" for name in names)
        print(row + f" | {speedup:>16.1f}x")


if __name__ == "__main__":
    main()
