"""Env steps per second of Gymnasium's MuJoCo v5 robots under each vector env.

    python benchmarks/mujoco_envs.py [--envs Hopper-v5 ...] [--num-envs 1 2 4 8]
                                     [--repeats 5] [--seconds 0.3]

Systems, each stepped with pre-drawn uniform random actions (drawn before the clock starts):

* ``direct``: N ``gym.make`` envs stepped in a Python loop, reset by hand when an episode
  ends (the floor for anything that steps them one by one in this process);
* ``SerialVectorEnv``: rlfoundations.envs.make_env (NEXT_STEP autoreset, no infos), with
  the lean step of rlfoundations.envs.lean for Hopper and Walker2d;
* ``Serial, Gymnasium's step``: the same with ``lean=False``;
* ``SyncVectorEnv``: gymnasium.vector.SyncVectorEnv (NEXT_STEP autoreset);
* ``AsyncVectorEnv``: gymnasium.vector.AsyncVectorEnv(shared_memory=True), one subprocess
  per env, so the workers can use the second core;
* ``mujoco.rollout`` (physics only, for reference): MuJoCo's C++ batched rollout of the
  same model, ``frame_skip`` mj_steps per env step for all N envs in one call, over 2
  threads, against a Python loop of ``mujoco.mj_step`` on N MjData. It computes states only:
  Gymnasium's rewards, termination and observations are Python code on top of each env's
  data (e.g. Hopper's healthy-state check), so using it would mean re-writing those in
  numpy for a batch, as envs/pendulum.py does for Pendulum.

Steps/s counts env steps (step calls x N), autoreset steps included, per wall second (the
only fair clock for AsyncVectorEnv, whose work is in other processes) and, for the
in-process systems, per CPU second of this thread (robust to a busy shared machine).
Random actions end Hopper and Walker2d episodes every 20 to 40 steps, so their figures
include many resets
(a trained policy's episodes last up to 1000 steps). Every repeat measures every system in
turn (interleaved, so the machine's noise falls on all alike); the table shows medians.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import _path  # noqa: F401  (before any import of mujoco: benchmarks/mujoco.py would shadow it)
import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from rlfoundations.envs import make_env

N_ACTIONS = 256


class Direct:
    """N envs in a Python loop, reset by hand at the end of an episode."""

    def __init__(self, env_id: str, n: int):
        self.envs = [gym.make(env_id) for _ in range(n)]
        self.action_space = gym.vector.utils.batch_space(self.envs[0].action_space, n)

    def reset(self, seed: int):
        for i, e in enumerate(self.envs):
            e.reset(seed=seed + i)

    def step(self, actions):
        for e, a in zip(self.envs, actions, strict=True):
            _, _, terminated, truncated, _ = e.step(a)
            if terminated or truncated:
                e.reset()

    def close(self):
        for e in self.envs:
            e.close()


class Gym:
    """A Gymnasium vector env behind the same small interface."""

    def __init__(self, envs):
        self.envs, self.action_space = envs, envs.action_space

    def reset(self, seed: int):
        self.envs.reset(seed=seed)

    def step(self, actions):
        self.envs.step(actions)

    def close(self):
        self.envs.close()


def systems(env_id: str) -> dict[str, Callable[[int], object]]:
    def fn():
        return gym.make(env_id)

    return {
        "direct": lambda n: Direct(env_id, n),
        "SerialVectorEnv": lambda n: Gym(make_env(env_id, n)),
        "Serial, Gymnasium's step": lambda n: Gym(make_env(env_id, n, lean=False)),
        "SyncVectorEnv": lambda n: Gym(gym.vector.SyncVectorEnv(
            [fn] * n, autoreset_mode=AutoresetMode.NEXT_STEP)),
        "AsyncVectorEnv": lambda n: Gym(gym.vector.AsyncVectorEnv(
            [fn] * n, shared_memory=True, autoreset_mode=AutoresetMode.NEXT_STEP)),
    }


def rate(system, n: int, actions: list, seconds: float) -> tuple[float, float]:
    """Env steps per second over about ``seconds``: per wall second, and per CPU second of
    this thread (meaningful for the in-process systems only: AsyncVectorEnv's work is in
    its workers)."""
    calls, start, cpu = 0, time.perf_counter(), time.thread_time()
    deadline = start + seconds
    while True:
        for k in range(20):
            system.step(actions[(calls + k) % N_ACTIONS])
        calls += 20
        now = time.perf_counter()
        if now >= deadline:
            return calls * n / (now - start), calls * n / (time.thread_time() - cpu)


class Physics:
    """Physics only: mujoco.rollout over N states vs a Python loop of mj_step."""

    def __init__(self, env_id: str, n: int, threads: int = 2):
        import mujoco
        from mujoco import rollout

        self.mujoco, self.rollout = mujoco, rollout
        env = gym.make(env_id).unwrapped
        self.model, self.frame_skip, self.n = env.model, env.frame_skip, n
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        env.reset(seed=0)
        size = mujoco.mj_stateSize(self.model, self.spec)
        state = np.empty(size)
        mujoco.mj_getState(self.model, env.data, state, self.spec)
        self.state = np.tile(state, (n, 1))
        self.datas = [mujoco.MjData(self.model) for _ in range(n)]
        self.pool = [mujoco.MjData(self.model) for _ in range(threads)]
        for d in self.datas:
            mujoco.mj_setState(self.model, d, state, self.spec)
        self.runner = rollout.Rollout(nthread=threads) if hasattr(rollout, "Rollout") else None

    def batched(self, controls: np.ndarray) -> None:
        """controls (N, nu): one env step (frame_skip mj_steps) of every env in one call."""
        ctrl = np.repeat(controls[:, None, :], self.frame_skip, axis=1)
        if self.runner is not None:
            out, _ = self.runner.rollout(self.model, self.pool, self.state, ctrl,
                                         nstep=self.frame_skip)
        else:
            out, _ = self.rollout.rollout(self.model, self.pool, self.state, ctrl,
                                          nstep=self.frame_skip, persistent_pool=True)
        self.state = out[:, -1]

    def loop(self, controls: np.ndarray) -> None:
        for d, c in zip(self.datas, controls, strict=True):
            d.ctrl[:] = c
            self.mujoco.mj_step(self.model, d, nstep=self.frame_skip)

    def close(self) -> None:
        if self.runner is not None:
            self.runner.close()


def physics_rates(env_id: str, n: int, repeats: int, seconds: float) -> dict[str, float]:
    ph = Physics(env_id, n)
    rng = np.random.default_rng(0)
    nu = ph.model.nu
    controls = [rng.uniform(-1, 1, size=(n, nu)) for _ in range(N_ACTIONS)]
    out: dict[str, list[float]] = {"mj_step loop (physics)": [], "mujoco.rollout (physics)": []}
    for fn in (ph.loop, ph.batched):  # warm-up
        for c in controls[:10]:
            fn(c)
    for _ in range(repeats):
        for name, fn in (("mj_step loop (physics)", ph.loop),
                         ("mujoco.rollout (physics)", ph.batched)):
            calls, start = 0, time.perf_counter()
            while time.perf_counter() - start < seconds:
                for k in range(20):
                    fn(controls[(calls + k) % N_ACTIONS])
                calls += 20
            out[name].append(calls * n / (time.perf_counter() - start))
    ph.close()
    return {k: statistics.median(v) for k, v in out.items()}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"])
    ap.add_argument("--num-envs", nargs="+", type=int, default=[1, 2, 4, 8])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=0.3)
    ap.add_argument("--no-physics", action="store_true", help="skip the mujoco.rollout rows")
    args = ap.parse_args(argv)
    table: dict[tuple[str, int], dict[str, float]] = {}
    cpu_rates: dict[tuple[str, int], dict[str, list[float]]] = {}
    for env_id in args.envs:
        for n in args.num_envs:
            made = {name: make(n) for name, make in systems(env_id).items()}
            rng = np.random.default_rng(0)
            space = made["direct"].action_space
            actions = [rng.uniform(space.low, space.high).astype(space.dtype)
                       for _ in range(N_ACTIONS)]
            for i, s in enumerate(made.values()):
                s.reset(seed=i)
                for k in range(20):  # warm-up
                    s.step(actions[k])
            rates: dict[str, list[float]] = {k: [] for k in made}
            for _ in range(args.repeats):
                for name, s in made.items():
                    wall, cpu = rate(s, n, actions, args.seconds)
                    rates[name].append(wall)
                    if name != "AsyncVectorEnv":
                        cpu_rates.setdefault((env_id, n), {}).setdefault(name, []).append(cpu)
            for s in made.values():
                s.close()
            table[env_id, n] = {k: statistics.median(v) for k, v in rates.items()}
            if not args.no_physics:
                table[env_id, n] |= physics_rates(env_id, n, args.repeats, args.seconds)
            best = max((k for k in table[env_id, n] if "physics" not in k),
                       key=table[env_id, n].get)
            print(f"{env_id} x{n}: " + ", ".join(f"{k} {v:,.0f}" for k, v in
                                                 table[env_id, n].items())
                  + f"  -> fastest env: {best}", flush=True)
    names = list(next(iter(table.values())))
    print("\n| env | num_envs | " + " | ".join(names) + " |")
    print("|---|---:|" + "---:|" * len(names))
    for (env_id, n), row in table.items():
        best = max((k for k in row if "physics" not in k), key=row.get)
        cells = [(f"**{row[k]:,.0f}**" if k == best else f"{row[k]:,.0f}") for k in names]
        print(f"| {env_id} | {n} | " + " | ".join(cells) + " |")
    inproc = list(next(iter(cpu_rates.values())))
    print("\nIn-process systems, env steps per CPU second of this thread (robust to load):")
    print("\n| env | num_envs | " + " | ".join(inproc) + " |")
    print("|---|---:|" + "---:|" * len(inproc))
    for (env_id, n), row in cpu_rates.items():
        print(f"| {env_id} | {n} | " + " | ".join(f"{statistics.median(row[k]):,.0f}"
                                                 for k in inproc) + " |")


if __name__ == "__main__":
    main()
