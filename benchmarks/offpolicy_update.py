"""One SAC or TD3 gradient step at the RL Zoo's HalfCheetah shapes, side by side.

    python benchmarks/offpolicy_update.py [--algos sac td3] [--threads 1 2] [--repeats 7]
                                          [--steps 100]
                                          [--systems sb3 reference batched fast]
                                          [--default-allocator]

The Zoo's settings: batch 256, one gradient step per env step, SAC 256-256 (actor and two
critics), TD3 400-300, HalfCheetah-v5's shapes (17 observations, 6 actions). A replay buffer
of random transitions stands in for the env (a step's cost does not depend on the values).
Systems, each timed over ``--steps`` gradient steps (minibatch sampling included, as in
Stable-Baselines3's ``train()``), in a fresh random order each repeat so that the shared
machine's noise falls on all of them alike; the table gives medians over ``--repeats``:

    sb3          Stable-Baselines3's ``train(gradient_steps=steps)``
    reference    ours, the autograd reference (``fast_update=False``; critics one by one)
    batched      ours, autograd with the critics batched (the fast path before the
                 hand-written one; ``autograd_batched``)
    fast         ours, the hand-written step (``algos/offpolicy_fast.py``, the default)

Time per step: this thread's CPU time at one torch thread (less moved by the other
processes of a shared machine than the wall clock), the wall clock at two.

The floor: the step's matmul FLOPs (``step_flops``, counted from the shapes) at the rate
this machine reaches on a 256-row product of the first hidden width at the row's thread
count (measured in the same run, ``matmul_gflops``); "of floor" is the floor over the fast
step's time.

The allocator: as the trainer does, glibc's malloc keeps the blocks a step frees
(``rlfoundations.memory.keep_freed_memory``; ``--default-allocator`` leaves it as it is);
the last column counts the fast step's minor page faults, each a page mapped afresh.
"""

from __future__ import annotations

import argparse
import random
import resource
import statistics
import time

import _path  # noqa: F401  (this folder last on sys.path: it would shadow mujoco)
import gymnasium as gym
import numpy as np
import torch

from rlfoundations.memory import keep_freed_memory

OBS, ACT, BATCH = 17, 6, 256
HIDDEN = {"sac": (256, 256), "td3": (400, 300)}
LR = {"sac": 3e-4, "td3": 1e-3}
FILL = 5000


def spaces():
    return (gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32),
            gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32))


def ours(algo: str, mode: str):
    from rlfoundations.algos import SAC, TD3
    from rlfoundations.settings import SACSettings, TD3Settings

    cls, settings = {"sac": (SAC, SACSettings), "td3": (TD3, TD3Settings)}[algo]
    s = settings(env="HalfCheetah-v5", fast_update=mode == "fast", buffer_size=FILL,
                 batch_size=BATCH, hidden=HIDDEN[algo], lr=LR[algo])
    torch.manual_seed(0)
    agent = cls(s, *spaces(), np.random.default_rng(0))
    agent.autograd_batched = mode == "batched"
    rng = np.random.default_rng(1)
    buf = agent.buffer
    buf.obs[:] = rng.standard_normal(buf.obs.shape)
    buf.next_obs[:] = rng.standard_normal(buf.obs.shape)
    buf.actions[:] = rng.uniform(-1, 1, buf.actions.shape)
    buf.rewards[:] = rng.standard_normal(FILL)
    buf.terminated[:] = rng.random(FILL) < 0.01
    buf.discounts[:] = 0.99
    buf.size, buf.pos = FILL, 0

    def run(steps: int) -> None:
        for _ in range(steps):
            agent._add(agent.learn_step(agent.sample()))
            agent.grad_steps += 1
        agent.update(None)  # the metrics read once, as once a trainer batch

    return run


def sb3(algo: str):
    import stable_baselines3 as sb3
    from stable_baselines3.common.logger import configure

    class Env(gym.Env):
        observation_space, action_space = spaces()

    cls = {"sac": sb3.SAC, "td3": sb3.TD3}[algo]
    model = cls("MlpPolicy", Env(), batch_size=BATCH, buffer_size=FILL, learning_starts=0,
                learning_rate=LR[algo], policy_kwargs={"net_arch": list(HIDDEN[algo])},
                device="cpu", seed=0)
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(1)
    for _ in range(FILL):
        model.replay_buffer.add(rng.standard_normal((1, OBS)), rng.standard_normal((1, OBS)),
                                rng.uniform(-1, 1, (1, ACT)), rng.standard_normal(1),
                                rng.random(1) < 0.01, [{}])

    def run(steps: int) -> None:
        model.train(gradient_steps=steps, batch_size=BATCH)

    return run


def step_flops(algo: str, policy_delay: int = 2) -> float:
    """The matmul FLOPs of one gradient step (2 per multiply-add; the elementwise work and
    Adam are left out): the fast step's products, the fewest the algorithm needs.

    SAC, B rows, actor A (obs -> h -> h -> 2 act), K = 2 critics C ([obs, act] -> h -> h -> 1),
    S(N) = sum of in x out over N's layers, S'(N) = without its first layer:
    actor on [s; s'] 2(2B)S(A); target critics on s' 2KB S(C); critics forward, weight and
    input gradients 2KB (2S(C) + S'(C)); through them for the actor 2KB (S(C) + S'(C) +
    act h); the actor's backward 2B (S(A) + S'(A)). TD3: the target actor on s' and the
    target critics, the critics' step, and every ``policy_delay`` steps the actor through
    Q_1 alone."""
    h1, h2 = HIDDEN[algo]
    if algo == "sac":
        a = [(OBS, h1), (h1, h2), (h2, 2 * ACT)]
    else:
        a = [(OBS, h1), (h1, h2), (h2, ACT)]
    c = [(OBS + ACT, h1), (h1, h2), (h2, 1)]
    S = lambda layers: sum(i * o for i, o in layers)  # noqa: E731
    sa, sa1, sc, sc1 = S(a), S(a[1:]), S(c), S(c[1:])
    b, k = BATCH, 2
    critics = 2 * k * b * (2 * sc + sc1)
    if algo == "sac":
        return (2 * 2 * b * sa + 2 * k * b * sc + critics
                + 2 * k * b * (sc + sc1 + ACT * h1) + 2 * b * (sa + sa1))
    actor = 2 * b * sa + 2 * b * (sc + sc1 + ACT * h1) + 2 * b * (sa + sa1)
    return 2 * b * sa + 2 * k * b * sc + critics + actor / policy_delay


def minor_faults() -> int:
    """This process's minor page faults so far (each a fresh page the allocator mapped)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def matmul_gflops(width: int, repeats: int = 200) -> float:
    """GFLOPS of (BATCH, width) @ (width, width) at torch's current thread count (best of 5)."""
    a, w = torch.randn(BATCH, width), torch.randn(width, width)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeats):
            torch.mm(a, w)
        best = min(best, (time.perf_counter() - t0) / repeats)
    return 2 * BATCH * width * width / best / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algos", nargs="+", default=["sac", "td3"])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--systems", nargs="+",
                        default=["sb3", "reference", "batched", "fast"])
    parser.add_argument("--default-allocator", action="store_true",
                        help="leave glibc's malloc thresholds as they are (the trainer sets "
                             "them: rlfoundations.memory.keep_freed_memory)")
    args = parser.parse_args()
    print(f"torch {torch.__version__}; batch {BATCH}; HalfCheetah shapes ({OBS} obs, {ACT} "
          f"actions); {args.steps} steps x {args.repeats} repeats; ms per gradient step "
          "(median; CPU time at 1 thread, wall at 2)")
    if not args.default_allocator:
        keep_freed_memory()  # as the trainer does
    ratios_of = [s for s in args.systems if s != "sb3"] if "sb3" in args.systems else []
    print("\n| algo | threads | " + " | ".join(args.systems) + " | "
          + "".join(f"SB3 / {s} | " for s in ratios_of)
          + "GFLOP a step | GFLOPS (256 rows) | floor ms | fast: of floor | page faults a "
          "step |")
    print("|---|---:|" + "---:|" * (len(args.systems) + len(ratios_of) + 5))
    for algo in args.algos:
        runs = {name: (sb3(algo) if name == "sb3" else ours(algo, name))
                for name in args.systems}
        for threads in args.threads:
            torch.set_num_threads(threads)
            for run in runs.values():
                run(10)  # warm-up (the thread pool, the allocator)
            clock = time.thread_time if threads == 1 else time.perf_counter
            times: dict[str, list[float]] = {name: [] for name in runs}
            faults = 0
            for _ in range(args.repeats):
                order = list(runs)
                random.shuffle(order)
                for name in order:
                    f0, t0 = minor_faults(), clock()
                    runs[name](args.steps)
                    times[name].append((clock() - t0) / args.steps * 1e3)
                    faults += minor_faults() - f0 if name == "fast" else 0
            med = {name: statistics.median(ts) for name, ts in times.items()}
            cells = [f"{med[n]:.2f}" for n in runs]
            ratios = ([f"{med['sb3'] / med[n]:.2f}x" for n in runs if n != "sb3"]
                      if "sb3" in med else [])
            flops, rate = step_flops(algo), matmul_gflops(HIDDEN[algo][0])
            floor = flops / rate / 1e6  # ms
            share = f"{floor / med['fast']:.0%}" if "fast" in med else ""
            per_step = f"{faults / (args.repeats * args.steps):.1f}" if "fast" in med else ""
            print(f"| {algo} | {threads} | " + " | ".join(cells + ratios)
                  + f" | {flops / 1e9:.3f} | {rate:.0f} | {floor:.2f} | {share} | {per_step} |",
                  flush=True)
    torch.set_num_threads(1)


if __name__ == "__main__":
    main()
