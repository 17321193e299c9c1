"""PPO on MuJoCo robots: ours against Stable-Baselines3 with the RL Zoo's settings.

    python benchmarks/mujoco.py throughput [--envs Hopper-v5 HalfCheetah-v5] [--seeds 0 1]
                                           [--steps 100000]
    python benchmarks/mujoco.py robot      [--envs Hopper-v5 HalfCheetah-v5 Walker2d-v5]
                                           [--seeds 0 1 2] [--steps 1000000] [--systems ours]
    python benchmarks/mujoco.py pendulums  [--envs InvertedPendulum-v5 ...] [--seeds 0 1 2]
    python benchmarks/mujoco.py table      RESULTS.json [RESULTS.json ...]
    (each run section also takes --out RESULTS.json, --systems ours sb3, --runs DIR,
     --sb3-threads N: SB3's torch threads, default 1, its fastest on small networks; its CPU
     clock is the process's in the throughput and robot sections only)

Sections:

throughput  Both systems at identical settings, the Zoo's (``benchmarks/presets/
            zoo-ppo-<ENV>.json``, which ours reads with ``--preset``; SB3 gets the same
            numbers under its own names, plus VecNormalize): env steps per second of
            training over ``--steps``, no evaluation during training, one deterministic
            10-episode evaluation at the end.
robot       Ours with its built-in presets (what ``rlf train ppo --env ENV`` runs), the full
            budget, a deterministic 10-episode evaluation every 10k steps: the training time
            at which the evaluation first reaches the RL Zoo's published 1M-step PPO score
            (Hopper 2410, HalfCheetah 5819, Walker2d 3479; v3), and the evaluation at the end
            (quality). ``--systems sb3`` runs SB3 with the Zoo's settings on the same seeds
            at ``--steps`` (evaluated at the end only).
pendulums   Time to solve InvertedPendulum-v5 (10-episode evaluation >= 950) and
            InvertedDoublePendulum-v5 (>= 9100): ours with no flags, SB3 with the Zoo's
            settings, one solved rule for both (benchmarks/_common.py's Judge: evaluate
            after the first update crossing each multiple of ``EVAL_EVERY``).

Clocks: training time excludes evaluation for both systems. Each run records wall time and
CPU time: this thread's where a system trains on it alone (the envs in-process, one torch
thread), so on an otherwise idle machine the two agree, and on a shared one CPU time is the
fairer clock; the process's where torch has more threads (HalfCheetah-v5's preset, SB3 with
``--sb3-threads 2``). The tables show both.

Every finished run is added to ``--out`` at once (rewritten atomically), and a rerun with the
same ``--out`` skips the runs already there: a long benchmark can be stopped and resumed, or
split across processes with one ``--out`` each and joined by ``table``.

Run as a script, this file's folder comes first on sys.path, where its name would shadow
the ``mujoco`` package that Gymnasium imports: ``benchmarks/_path.py``, imported first,
moves the folder to the end.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import _common
import _path  # before anything imports mujoco: this file's name would shadow it
import numpy as np
from _common import med

PRESETS = _path.HERE / "presets"
EVAL_EPISODES = 10
SB3_THREADS = 1
"""SB3's torch threads (``--sb3-threads``)."""
ZOO_SCORE = _common.ZOO_PPO_SCORE
SOLVED = {"InvertedPendulum-v5": 950.0, "InvertedDoublePendulum-v5": 9100.0}
EVAL_EVERY = {"InvertedPendulum-v5": 1000, "InvertedDoublePendulum-v5": 5000}
PENDULUM_BUDGET = {"InvertedPendulum-v5": 100_000, "InvertedDoublePendulum-v5": 300_000}
ROBOT_EVAL_EVERY = 10_000


def preset(env_id: str) -> dict:
    return json.loads((PRESETS / f"zoo-ppo-{env_id}.json").read_text())


# ------------------------------------------------------------------------ SB3's side
def sb3_model(env_id: str, seed: int):
    """SB3 PPO with the Zoo's settings for ``env_id`` and VecNormalize, ``SB3_THREADS``
    torch threads."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.utils import get_linear_fn
    from stable_baselines3.common.vec_env import VecNormalize
    from torch import nn

    torch.set_num_threads(SB3_THREADS)
    p = preset(env_id)
    env = VecNormalize(make_vec_env(env_id, n_envs=p["num_envs"], seed=seed),
                       norm_obs=p["normalize_obs"], norm_reward=p["normalize_reward"],
                       gamma=p["gamma"])
    lr = get_linear_fn(p["lr"], 0.0, 1.0) if p["anneal_lr"] else p["lr"]
    policy_kwargs = dict(log_std_init=p["log_std_init"], ortho_init=p["ortho_init"],
                         activation_fn={"relu": nn.ReLU, "tanh": nn.Tanh}[p["activation"]],
                         net_arch=dict(pi=list(p["hidden"]), vf=list(p["vf_hidden"])))
    model = PPO("MlpPolicy", env, device="cpu", seed=seed, verbose=0, n_steps=p["n_steps"],
                batch_size=p["batch_size"], n_epochs=p["n_epochs"], gamma=p["gamma"],
                gae_lambda=p["gae_lambda"], learning_rate=lr, clip_range=p["clip_range"],
                ent_coef=p["ent_coef"], vf_coef=p["vf_coef"],
                max_grad_norm=p["max_grad_norm"], policy_kwargs=policy_kwargs)
    return model, env


def sb3_act(model, env):
    """The deterministic policy on raw observations (the training statistics, frozen)."""
    return lambda obs: model.predict(env.normalize_obs(obs), deterministic=True)[0]


def sb3_clocked(model, steps: int, callback=None) -> tuple[float, float]:
    """model.learn(steps): (wall s, CPU s: this thread's, the process's with more threads)."""
    cpu = time.thread_time if SB3_THREADS == 1 else time.process_time
    t0, c0 = time.perf_counter(), cpu()
    model.learn(total_timesteps=steps, callback=callback)
    return time.perf_counter() - t0, cpu() - c0


def sb3_fixed(env_id: str, seed: int, steps: int, eval_episodes: int = EVAL_EPISODES) -> dict:
    """SB3 over a fixed budget, evaluated at the end only (NaN with no episodes)."""
    model, env = sb3_model(env_id, seed)
    wall, cpu = sb3_clocked(model, steps)
    mean = float("nan")
    if eval_episodes:
        envs = _common.eval_envs(env_id, 10_000 + seed, eval_episodes)
        mean = float(_common.evaluate(sb3_act(model, env), envs).mean())
        envs.close()
    env.close()
    return {"env_steps": int(model.num_timesteps), "train_s": wall, "train_cpu_s": cpu,
            "eval_mean": mean, "torch_threads": SB3_THREADS}


def sb3_solve(env_id: str, seed: int, target: float, every: int, budget: int) -> dict:
    """SB3 under the Judge's solved rule (evaluation time excluded); stops once solved."""
    from stable_baselines3.common.callbacks import BaseCallback

    model, env = sb3_model(env_id, seed)
    judge = _common.Judge(env_id, seed, sb3_act(model, env), every, target=target,
                          episodes=EVAL_EPISODES)

    class SolvedRule(BaseCallback):
        def _on_training_start(self) -> None:
            judge.start()

        def _on_rollout_start(self) -> None:  # just after the previous update
            judge.after_update(self.num_timesteps)

        def _on_step(self) -> bool:
            return not judge.solved

    model.learn(total_timesteps=budget, callback=SolvedRule())
    r = judge.result("SB3")
    env.close()
    return {"solved": r.solved, "train_s": r.time_s, "train_cpu_s": r.cpu_s,
            "env_steps": r.env_steps, "eval_mean": r.eval_mean}


# ------------------------------------------------------------------------ our side
def ours(env_id: str, seed: int, **settings) -> dict:
    from rlfoundations import train

    s = train("ppo", env=env_id, seed=seed, quiet=True, eval_episodes=EVAL_EPISODES,
              **settings)
    solved = bool(s["solved"])
    return {"solved": solved, "env_steps": s["env_steps"], "train_s": s["train_wall_s"],
            "train_cpu_s": s["train_cpu_s"], "eval_mean": s["final_eval_mean"],
            "solved_at_s": s["solved_at_train_wall_s"],
            "solved_at_env_steps": s["solved_at_env_steps"],
            "updates_by_torch_threads": s["updates_by_torch_threads"],
            "run_dir": s.get("run_dir")}


# ------------------------------------------------------------------------ sections
def section_runs(args) -> list[tuple[str, str, int, Callable[[], dict]]]:
    """(system, env, seed, thunk) for the chosen section, seeds alternating the order."""
    runs = []
    for env_id in args.envs:
        for seed in args.seeds:
            systems = args.systems if seed % 2 == 0 else args.systems[::-1]
            for system in systems:
                runs.append((system, env_id, seed, _thunk(args, system, env_id, seed)))
    return runs


def _thunk(args, system: str, env_id: str, seed: int):
    if args.section == "throughput":
        if system == "sb3":
            return lambda: sb3_fixed(env_id, seed, args.steps)
        return lambda: ours(env_id, seed, preset=str(PRESETS / f"zoo-ppo-{env_id}.json"),
                            total_timesteps=args.steps, eval_every=0, save=False)
    if args.section == "robot":
        if system == "sb3":
            return lambda: sb3_fixed(env_id, seed, args.steps)
        run_dir = Path(args.runs) / f"{env_id}-seed{seed}"

        def robot() -> dict:
            r = ours(env_id, seed, total_timesteps=args.steps, eval_every=ROBOT_EVAL_EVERY,
                     target=ZOO_SCORE.get(env_id), run_dir=str(run_dir), overwrite=True,
                     checkpoint_every_s=0)
            r["curve"] = _common.our_curve(str(run_dir))
            return r
        return robot
    # pendulums
    target, every, budget = SOLVED[env_id], EVAL_EVERY[env_id], PENDULUM_BUDGET[env_id]
    if system == "sb3":
        return lambda: sb3_solve(env_id, seed, target, every, budget)

    def pendulum() -> dict:
        r = ours(env_id, seed, eval_every=every, stop_when_solved=True, target=target,
                 save=False)
        if r["solved"]:  # the time and steps at solving
            r["train_s"], r["env_steps"] = r["solved_at_s"], r["solved_at_env_steps"]
        return r
    return pendulum


def run_section(args) -> None:
    steps = None if args.section == "pendulums" else args.steps
    print_tables(_common.run_resumable(Path(args.out), args.section, steps, "env",
                                       section_runs(args)))


# ------------------------------------------------------------------------ tables
def print_tables(results: list[dict]) -> None:
    ok = [r for r in results if "error" not in r]
    for r in results:
        if "error" in r:
            print(f"# FAILED {r['section']} {r['system']} {r['env']} seed {r['seed']}: "
                  f"{r['error']}")
    thr = [r for r in ok if r["section"] == "throughput"]
    if thr:
        print("\n### Throughput at identical settings (the Zoo's)\n")
        print("| env | system | seeds | env steps | median train s (wall) | env steps/s (wall)"
              " | env steps/s (CPU) | ours/SB3 (wall) | ours/SB3 (CPU) | eval at end |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---|")
        for env_id in dict.fromkeys(r["env"] for r in thr):
            rows = {s: [r for r in thr if r["env"] == env_id and r["system"] == s]
                    for s in ("sb3", "ours")}
            rate = {s: (med(r["env_steps"] / r["train_s"] for r in rs),
                        med(r["env_steps"] / r["train_cpu_s"] for r in rs))
                    for s, rs in rows.items() if rs}
            for s, rs in rows.items():
                if not rs:
                    continue
                ratio = ("" if "sb3" not in rate or s != "ours" else
                         f"{rate['ours'][0] / rate['sb3'][0]:.1f}x | "
                         f"{rate['ours'][1] / rate['sb3'][1]:.1f}x")
                print(f"| {env_id} | {s} | {len(rs)} | {rs[0]['env_steps']} | "
                      f"{med(r['train_s'] for r in rs):.1f} | {rate[s][0]:.0f} | "
                      f"{rate[s][1]:.0f} | {ratio or ' | '} | "
                      + ", ".join(f"{r['eval_mean']:.0f}" for r in rs) + " |")
        sb3_rate = {env_id: med(r["env_steps"] / r["train_s"] for r in thr
                                if r["env"] == env_id and r["system"] == "sb3")
                    for env_id in dict.fromkeys(r["env"] for r in thr)}
    else:
        sb3_rate = {}
    rob = [r for r in ok if r["section"] == "robot"]
    if rob:
        print("\n### A good robot: ours with its presets (time to the Zoo's score, and "
              "quality at the end)\n")
        print("| env | system | seed | budget | reached Zoo score at (train s / env steps) "
              "| SB3's 1M steps at its measured rate (s) | fraction | eval at end | Zoo v3 |")
        print("|---|---|---:|---:|---|---:|---:|---:|---:|")
        for r in rob:
            sb3_1m = 1e6 / sb3_rate[r["env"]] if r["env"] in sb3_rate else float("nan")
            at = r.get("solved_at_s")
            reached = (f"{at:.0f} s / {r['solved_at_env_steps'] / 1000:.0f}k" if at else
                       "not reached")
            frac = f"{at / sb3_1m:.2f}" if at and sb3_1m == sb3_1m else "-"
            print(f"| {r['env']} | {r['system']} | {r['seed']} | {r['steps']} | {reached} | "
                  f"{sb3_1m:.0f} | {frac} | {r['eval_mean']:.0f} | "
                  f"{ZOO_SCORE.get(r['env'], float('nan')):.0f} |")
        for env_id in dict.fromkeys(r["env"] for r in rob):
            for system in ("ours", "sb3"):
                rs = [r for r in rob if r["env"] == env_id and r["system"] == system]
                if rs:
                    times = [r.get("solved_at_s") or float("inf") for r in rs]
                    reached = sum(t < float("inf") for t in times)
                    median_t = statistics.median(times)
                    shown = "not reached" if median_t == float("inf") else f"{median_t:.0f} s"
                    print(f"\n{env_id} {system}: median eval at end "
                          f"{med(r['eval_mean'] for r in rs):.0f} over {len(rs)} seeds; the "
                          f"Zoo score reached on {reached} of {len(rs)}, median time {shown}")
    pen = [r for r in ok if r["section"] == "pendulums"]
    if pen:
        print("\n### Pendulums: time to solve (evaluation excluded)\n")
        print("| env | system | per seed: train s / env steps | median s | solved | "
              "SB3/ours |")
        print("|---|---|---|---:|---:|---:|")
        for env_id in dict.fromkeys(r["env"] for r in pen):
            base = med(r["train_s"] for r in pen if r["env"] == env_id and r["system"] == "sb3")
            for system in ("sb3", "ours"):
                rs = [r for r in pen if r["env"] == env_id and r["system"] == system]
                if not rs:
                    continue
                cells = ", ".join(f"{r['train_s']:.1f} / {r['env_steps'] / 1000:.0f}k"
                                  + ("" if r["solved"] else "*") for r in rs)
                t = med(r["train_s"] for r in rs)
                print(f"| {env_id} | {system} | {cells} | {t:.1f} | "
                      f"{sum(r['solved'] for r in rs)}/{len(rs)} | {base / t:.1f}x |")
        print("\n(* unsolved: the whole budget's time and steps)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("section", choices=["throughput", "robot", "pendulums", "table"])
    ap.add_argument("files", nargs="*", help="table: the result files to join")
    ap.add_argument("--envs", nargs="+")
    ap.add_argument("--seeds", nargs="+", type=int)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--systems", nargs="+", choices=["ours", "sb3"])
    ap.add_argument("--out", default=None, help="results file (default: mujoco-SECTION.json)")
    ap.add_argument("--runs", default=None, help="robot: where our run folders go")
    ap.add_argument("--sb3-threads", type=int, default=1, help="SB3's torch threads")
    args = ap.parse_args(argv)
    global SB3_THREADS
    SB3_THREADS = args.sb3_threads
    if args.section == "table":
        results = [r for f in args.files for r in json.loads(Path(f).read_text())["results"]]
        print_tables(results)
        return
    defaults = {"throughput": (["Hopper-v5", "HalfCheetah-v5"], [0, 1], 100_000,
                               ["sb3", "ours"]),
                "robot": (["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"], [0, 1, 2],
                          1_000_000, ["ours"]),
                "pendulums": (list(SOLVED), [0, 1, 2], None, ["sb3", "ours"])}[args.section]
    args.envs = args.envs or defaults[0]
    args.seeds = args.seeds if args.seeds is not None else defaults[1]
    args.steps = args.steps or defaults[2]
    args.systems = args.systems or defaults[3]
    args.out = args.out or f"mujoco-{args.section}.json"
    args.runs = args.runs or tempfile.mkdtemp(prefix="mujoco-runs-")
    info = _common.machine()
    print(f"# {info['cpu']}, {info['cores']} cores, torch {info['torch']}, gymnasium "
          f"{info['gymnasium']}, stable-baselines3 {info.get('stable_baselines3')}, "
          f"{info['date']}; {args.section}: {args.envs} seeds {args.seeds} steps {args.steps} "
          f"systems {args.systems} -> {args.out}", flush=True)
    np.seterr(all="ignore")
    run_section(args)


if __name__ == "__main__":
    main()
