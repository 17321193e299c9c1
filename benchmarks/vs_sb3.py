"""PPO: ours vs Stable-Baselines3 (RL Zoo hyperparameters), time and env steps to solve.

    python benchmarks/vs_sb3.py [--envs CartPole-v1 Pendulum-v1] [--seeds 5] [--quick]
                                [--sb3-threads 1] [--json PATH]

Both libraries run alternately on the same seeds under one solved rule
(benchmarks/_common.py): a deterministic 20-episode evaluation after the first update
crossing each multiple of 4096 env steps (SB3: at the start of the next rollout, i.e. right
after the update, as our trainer does); solved at CartPole-v1 >= 475, Pendulum-v1 >= -200;
evaluation time excluded from the clock; an unsolved seed counts its whole budget's time.
Ours runs its built-in preset, no hyperparameters given (the preset is read once at the
start, so a preset edited while this runs does not mix into one table). One torch
thread for both by default (ours always uses one; it is also SB3's fastest for nets this
small on 2 cores: measure with --sb3-threads 0 for torch's default).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch
from _common import Judge, Result, dump_json, machine, print_table
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from rlfoundations import train
from rlfoundations.settings import builtin_presets
from rlfoundations.trainer import settings_for

EVAL_EVERY = 4096
BUDGET = {"CartPole-v1": 100_000, "Pendulum-v1": 150_000}


def linear(start: float):
    return lambda progress_remaining: progress_remaining * start  # RL Zoo's lin_<start>


ZOO = {  # rl-baselines3-zoo hyperparams/ppo.yml
    "CartPole-v1": dict(n_envs=8, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98,
                        n_epochs=20, ent_coef=0.0, learning_rate=linear(1e-3),
                        clip_range=linear(0.2)),
    "Pendulum-v1": dict(n_envs=4, n_steps=1024, gae_lambda=0.95, gamma=0.9, n_epochs=10,
                        ent_coef=0.0, learning_rate=1e-3, clip_range=0.2, use_sde=True,
                        sde_sample_freq=4),
}


class SolvedRule(BaseCallback):
    """Evaluates when a rollout starts (just after the previous update); stops once solved."""

    def __init__(self, judge: Judge):
        super().__init__()
        self.judge = judge

    def _on_training_start(self) -> None:
        self.judge.start()

    def _on_rollout_start(self) -> None:
        self.judge.after_update(self.num_timesteps)

    def _on_step(self) -> bool:
        return not self.judge.solved


def sb3(env_id: str, seed: int, threads: int) -> Result:
    if threads:
        torch.set_num_threads(threads)
    kwargs = dict(ZOO[env_id])
    envs = make_vec_env(env_id, n_envs=kwargs.pop("n_envs"), seed=seed)
    model = PPO("MlpPolicy", envs, seed=seed, device="cpu", verbose=0, **kwargs)
    judge = Judge(env_id, seed, lambda obs: model.predict(obs, deterministic=True)[0],
                  EVAL_EVERY)
    model.learn(BUDGET[env_id], callback=SolvedRule(judge))
    envs.close()
    return judge.result("SB3")


def ours(env_id: str, seed: int, preset: str) -> Result:
    s = train("ppo", env=env_id, seed=seed, eval_every=EVAL_EVERY, stop_when_solved=True,
              save=False, quiet=True, preset=preset)
    solved = s["solved"]
    return Result("ours", env_id, seed, solved,
                  s["solved_at_train_wall_s"] if solved else s["train_wall_s"],
                  s["solved_at_env_steps"] if solved else s["env_steps"], s["final_eval_mean"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(BUDGET), choices=list(BUDGET))
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1")
    parser.add_argument("--quick", action="store_true", help="2 seeds: a smoke run")
    parser.add_argument("--sb3-threads", type=int, default=1,
                        help="torch threads for SB3 (0: leave torch's default)")
    parser.add_argument("--json", metavar="PATH", help="also write the results here")
    args = parser.parse_args()
    default_threads = torch.get_num_threads()
    info = machine()
    print(f"# {info['cpu']}, {info['cores']} cores, torch {info['torch']}, gymnasium "
          f"{info['gymnasium']}, stable-baselines3 {info['stable_baselines3']}, {info['date']}")
    print(f"# SB3 torch threads: {args.sb3_threads or default_threads}; ours: 1")
    everything: list[Result] = []
    presets: dict[str, dict] = {}
    tmp = tempfile.mkdtemp(prefix="vs_sb3-")
    for env_id in args.envs:
        # The built-in preset, frozen for all seeds (it is read from disk on every train()).
        presets[env_id] = builtin_presets("ppo").get(env_id, {})
        preset_file = Path(tmp) / f"{env_id}.json"
        preset_file.write_text(json.dumps(presets[env_id]))
        budget = settings_for("ppo", env=env_id, preset=str(preset_file)).total_timesteps
        print(f"# ours on {env_id}: preset {json.dumps(presets[env_id])}")
        if budget != BUDGET[env_id]:
            print(f"# NOTE: our preset's budget {budget} != SB3's {BUDGET[env_id]}")
        results: dict[str, list[Result]] = {"SB3 (RL Zoo)": [], "ours (preset)": []}
        for seed in range(2 if args.quick else args.seeds):
            names = list(results) if seed % 2 == 0 else list(results)[::-1]  # alternate
            for name in names:
                r = sb3(env_id, seed, args.sb3_threads) if name.startswith("SB3") \
                    else ours(env_id, seed, str(preset_file))
                results[name].append(r)
                print(f"{env_id} seed {seed} {name}: {'solved' if r.solved else 'UNSOLVED'} "
                      f"{r.time_s:.2f} s {r.env_steps} steps (eval {r.eval_mean:.1f})",
                      flush=True)
        print_table(f"PPO {env_id}: train s / env steps to solve (20-episode deterministic "
                    f"eval >= {Judge.target(env_id):g}, every {EVAL_EVERY} steps)",
                    results, "SB3 (RL Zoo)", "SB3/ours")
        everything += [r for rs in results.values() for r in rs]
    dump_json(args.json, info, everything, eval_every=EVAL_EVERY, budget=BUDGET,
              sb3_threads=args.sb3_threads or default_threads, ours_presets=presets,
              zoo={k: {a: (b if not callable(b) else f"lin_{b(1.0):g}") for a, b in v.items()}
                   for k, v in ZOO.items()})


if __name__ == "__main__":
    main()
