"""One env step of Hopper-v5 and Walker2d-v5: Gymnasium's own ``step`` against the lean one
(rlfoundations.envs.lean, the same MDP bit for bit), and the physics alone.

    python benchmarks/lean_envs.py [--envs Hopper-v5 Walker2d-v5] [--steps 2000] [--repeats 9]

Each system steps one env (``gym.make``, its wrappers included, the env checker off as in
``make_env``) with small pre-drawn random actions (0.1 of the bounds, so that episodes last
hundreds of steps, as a learning policy's do; resets are Gymnasium's code in both). The
physics alone (``mj_step`` for ``frame_skip`` frames and ``mj_rnePostConstraint``) is timed
inside a third env's lean steps, around its ``do_simulation``, on the same trajectory.
Every repeat times each system in turn (interleaved, so a shared machine's noise falls on
all alike); the table shows median microseconds of this thread's CPU time per step.
"""

from __future__ import annotations

import argparse
import statistics
import time

import _path  # noqa: F401  (before any import of mujoco: benchmarks/mujoco.py would shadow it)
import gymnasium as gym
import numpy as np

from rlfoundations.envs.lean import LEAN, lean_spec


def per_step(env, actions: np.ndarray) -> float:
    """CPU microseconds per ``env.step`` over ``actions``, resetting where episodes end."""
    start = time.thread_time()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return (time.thread_time() - start) / len(actions) * 1e6


def timed_physics(env) -> list[float]:
    """Make ``env``'s ``do_simulation`` (the physics: ctrl, ``mj_step`` for ``frame_skip``
    frames, ``mj_rnePostConstraint``) add its CPU time to the returned list's one entry."""
    u, spent = env.unwrapped, [0.0]
    inner = u.do_simulation

    def do_simulation(ctrl, n_frames):
        start = time.thread_time()
        inner(ctrl, n_frames)
        spent[0] += time.thread_time() - start

    u.do_simulation = do_simulation
    return spent


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=list(LEAN))
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    print("| env | Gymnasium's step (us) | lean step (us) | physics alone (us) | "
          "Python around the physics: Gymnasium / lean |")
    print("|---|---:|---:|---:|---|")
    for env_id in args.envs:
        gym_env = gym.make(env_id, disable_env_checker=True)
        lean_env = gym.make(lean_spec(gym.spec(env_id)), disable_env_checker=True)
        space = gym_env.action_space
        actions = 0.1 * np.random.default_rng(0).uniform(
            space.low, space.high, (args.steps, *space.shape)).astype(space.dtype)
        timed = gym.make(lean_spec(gym.spec(env_id)), disable_env_checker=True)
        spent = timed_physics(timed)
        times: dict[str, list[float]] = {"gym": [], "lean": [], "physics": []}
        for rep in range(args.repeats):
            for name, env in (("gym", gym_env), ("lean", lean_env)):
                env.reset(seed=rep)
                times[name].append(per_step(env, actions))
            timed.reset(seed=rep)
            spent[0] = 0.0
            per_step(timed, actions)
            times["physics"].append(spent[0] / len(actions) * 1e6)
        g, lean, phys = (statistics.median(times[k]) for k in ("gym", "lean", "physics"))
        print(f"| {env_id} | {g:.0f} | {lean:.0f} | {phys:.0f} | {g - phys:.0f} / "
              f"{lean - phys:.0f} |", flush=True)


if __name__ == "__main__":
    main()
