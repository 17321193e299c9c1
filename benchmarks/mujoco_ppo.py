"""PPO at the RL Zoo's MuJoCo settings: env steps/s of training (issue 8). SB3 side only so far.

    python benchmarks/mujoco_ppo.py [--envs Hopper-v5 HalfCheetah-v5] [--seeds 0 1]
                                [--steps 100000] [--eval-episodes 10] [--json out.json]

Stable-Baselines3 PPO with the hyperparameters of ``benchmarks/presets/zoo-ppo-<env>.json``
(rl-baselines3-zoo's hyperparams/ppo.yml ``*-v3`` entries, in this project's setting names),
``VecNormalize`` (observations and rewards, clip 10, its gamma the preset's, as the Zoo
sets it), ``make_vec_env`` envs, ``device="cpu"`` and one torch thread (SB3's fastest
setting here, see docs/benchmarks.md). Training time is ``model.learn`` alone, as wall time
and as this thread's CPU time (robust to a busy shared machine; SB3 runs in one thread
here, DummyVecEnv and all): model
construction and the final evaluation are outside the clock, and nothing evaluates during
training; a callback records the wall time at the end of each rollout, so steps/s can also
be read after the first update (``--json``).

The final evaluation: ``--eval-episodes`` deterministic episodes on a fresh env seeded
10 000 + seed, with the training run's observation statistics frozen, returns raw.

Our side (the lead's fast PPO path) is to be added next to ``run_sb3`` with the same presets.
Not named benchmarks/mujoco.py: run as a script, that file would sit first on sys.path and
shadow the ``mujoco`` package (Gymnasium's import of it then fails).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

PRESETS = Path(__file__).parent / "presets"


def preset(env_id: str) -> dict:
    return json.loads((PRESETS / f"zoo-ppo-{env_id}.json").read_text())


def sb3_kwargs(p: dict) -> dict:
    """Our setting names -> SB3 PPO's keyword arguments."""
    from stable_baselines3.common.utils import get_linear_fn
    from torch import nn

    lr = get_linear_fn(p["lr"], 0.0, 1.0) if p["anneal_lr"] else p["lr"]
    return dict(n_steps=p["n_steps"], batch_size=p["batch_size"], n_epochs=p["n_epochs"],
                gamma=p["gamma"], gae_lambda=p["gae_lambda"], learning_rate=lr,
                clip_range=p["clip_range"], ent_coef=p["ent_coef"], vf_coef=p["vf_coef"],
                max_grad_norm=p["max_grad_norm"],
                policy_kwargs=dict(log_std_init=p["log_std_init"], ortho_init=p["ortho_init"],
                                   activation_fn={"relu": nn.ReLU, "tanh": nn.Tanh}[
                                       p["activation"]],
                                   net_arch=dict(pi=list(p["hidden"]), vf=list(p["vf_hidden"]))))


def run_sb3(env_id: str, seed: int, steps: int, eval_episodes: int) -> dict:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    p = preset(env_id)
    env = VecNormalize(make_vec_env(env_id, n_envs=p["num_envs"], seed=seed),
                       norm_obs=p["normalize_obs"], norm_reward=p["normalize_reward"],
                       gamma=p["gamma"])
    model = PPO("MlpPolicy", env, device="cpu", seed=seed, verbose=0, **sb3_kwargs(p))

    class WallClock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t0 = time.perf_counter()
            self.marks: list[tuple[int, float]] = []

        def _on_rollout_end(self) -> None:
            self.marks.append((self.num_timesteps, time.perf_counter() - self.t0))

        def _on_step(self) -> bool:
            return True

    clock = WallClock()
    t0, c0 = time.perf_counter(), time.thread_time()
    clock.t0 = t0
    model.learn(total_timesteps=steps, callback=clock)
    train_s, train_cpu_s = time.perf_counter() - t0, time.thread_time() - c0
    eval_mean = float("nan")
    if eval_episodes:
        eval_mean = evaluate_sb3(model, env, env_id, seed, eval_episodes)
    env.close()
    return {"system": "SB3", "env": env_id, "seed": seed, "env_steps": model.num_timesteps,
            "train_s": train_s, "train_cpu_s": train_cpu_s,
            "steps_per_s": model.num_timesteps / train_s,
            "steps_per_cpu_s": model.num_timesteps / train_cpu_s,
            "eval_mean": eval_mean, "marks": clock.marks}


def evaluate_sb3(model, train_env, env_id: str, seed: int, episodes: int) -> float:
    """Deterministic episodes with the training statistics frozen; raw returns."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env(env_id, n_envs=1, seed=10_000 + seed), training=False,
                       norm_reward=False)
    env.obs_rms = train_env.obs_rms
    returns = []
    obs = env.reset()
    total = 0.0
    while len(returns) < episodes:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, done, _ = env.step(action)
        total += float(env.get_original_reward()[0])
        if done[0]:
            returns.append(total)
            total = 0.0
    env.close()
    return float(np.mean(returns))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=["Hopper-v5", "HalfCheetah-v5"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    results = []
    for env_id in args.envs:
        for seed in args.seeds:
            r = run_sb3(env_id, seed, args.steps, args.eval_episodes)
            results.append(r)
            print(f"{r['system']} {env_id} seed {seed}: {r['env_steps']} steps in "
                  f"{r['train_s']:.1f} s = {r['steps_per_s']:.0f} env steps/s "
                  f"({r['steps_per_cpu_s']:.0f} per CPU second); eval {r['eval_mean']:.0f}",
                  flush=True)
    print("\n| system | env | seeds | env steps | median train s | median env steps/s | "
          "per CPU s | eval mean (per seed) |")
    print("|---|---|---:|---:|---:|---:|---:|---|")
    for env_id in args.envs:
        rs = [r for r in results if r["env"] == env_id]
        print(f"| SB3 | {env_id} | {len(rs)} | {rs[0]['env_steps']} | "
              f"{statistics.median(r['train_s'] for r in rs):.1f} | "
              f"{statistics.median(r['steps_per_s'] for r in rs):.0f} | "
              f"{statistics.median(r['steps_per_cpu_s'] for r in rs):.0f} | "
              + ", ".join(f"{r['eval_mean']:.0f}" for r in rs) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
