"""Off-policy learning: ours (DQN, SAC, TD3) against Stable-Baselines3, side by side.

    python benchmarks/offpolicy.py throughput [--algos sac td3] [--envs HalfCheetah-v5 Hopper-v5]
                                              [--seeds 0 1] [--learning-steps 20000]
    python benchmarks/offpolicy.py solve      [--cases dqn:CartPole-v1 sac:Pendulum-v1
                                               sac:InvertedDoublePendulum-v5] [--seeds 0 1 2]
    python benchmarks/offpolicy.py table      RESULTS.json [RESULTS.json ...]
    python benchmarks/offpolicy.py efficiency RUN_DIR [RUN_DIR ...]
    (each run section also takes --out RESULTS.json and --systems ours ours-1t sb3 sb3-ours)

Sections:

throughput  Identical settings, the RL Zoo's (``benchmarks/presets/zoo-<ALGO>-<ENV>.json``,
            which ours reads with ``--preset``; SB3 gets the same numbers under its own
            names): env steps per second of the *learning phase*, from ``learning_starts``
            (10k random steps, excluded) over ``--learning-steps`` more. Systems: ``ours``
            as its preset runs (``torch_threads auto``: one or two threads, timed), ``ours-1t``
            at one torch thread, ``sb3`` at one torch thread (its fastest here), ``sbx``
            (Stable-Baselines3 in JAX, its own threads; ``--sbx-python``, see
            ``sbx_throughput``).
solve       Time to solve with no flags: ours with its built-in preset, SB3 with the Zoo's
            settings, one rule for both (``_common.Judge``: a deterministic 10-episode
            evaluation after each multiple of ``EVAL_EVERY`` env steps, evaluation time
            excluded; stop when the mean reaches the target). ``sb3-ours``: SB3 with our
            preset's settings, to tell the preset's share from the implementation's.
efficiency  Sample efficiency and quality, from runs made with ``rlf train sac|td3 --env ENV
            --eval-every 10000`` (hours each: they checkpoint, and ``rlf train --resume``
            continues them; a run still going is read as far as it got): the first
            evaluation at or above the Zoo's 1M-step PPO score (env steps, train wall s),
            the best, and the evaluation at 1M against the Zoo's 1M-step SAC score. A run
            made with ``--target SCORE --stop-when-solved`` ends at that evaluation, so
            its summary's ``train_cpu_s`` is the CPU time to the score (at one torch
            thread about its wall time on an idle core, where the wall time of a run
            beside others says little).

Every finished run is added to ``--out`` at once (rewritten atomically), and a rerun with the
same ``--out`` skips the runs already there. Run as a script, this folder would shadow the
``mujoco`` package: ``_path`` moves it to the end of sys.path.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import _common
import _path  # before anything imports mujoco: this file's name would shadow it
from _common import med

PRESETS = _path.HERE / "presets"
EVAL_EPISODES = 10
TARGETS = {"CartPole-v1": 475.0, "Pendulum-v1": -200.0, "InvertedDoublePendulum-v5": 9100.0,
           "InvertedPendulum-v5": 950.0}
EVAL_EVERY = {"CartPole-v1": 1000, "Pendulum-v1": 1000, "InvertedDoublePendulum-v5": 5000,
              "InvertedPendulum-v5": 1000}
SBX_JIT_STEPS = 200
"""SBX's first learning steps, in which JAX compiles its update: not timed."""
SOLVE_BUDGET = {"CartPole-v1": 200_000, "Pendulum-v1": 20_000,
                "InvertedDoublePendulum-v5": 300_000, "InvertedPendulum-v5": 100_000}


def zoo(algo: str, env_id: str) -> dict:
    return json.loads((PRESETS / f"zoo-{algo}-{env_id}.json").read_text())


# ------------------------------------------------------------------------ Stable-Baselines3
def sb3_model(algo: str, env_id: str, seed: int, p: dict | None = None, lib: str = "sb3"):
    """SB3's algorithm (or, ``lib`` "sbx", SBX's: the same API on JAX) with the settings
    ``p`` (default: the Zoo's for (algo, env)); SB3 at one torch thread."""
    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.noise import NormalActionNoise

    if lib == "sbx":
        import sbx as sb3
    else:
        import stable_baselines3 as sb3
        import torch

        torch.set_num_threads(1)
    p = zoo(algo, env_id) if p is None else p
    env = gym.make(env_id)
    kw = dict(learning_rate=p.get("lr"), buffer_size=p.get("buffer_size"),
              learning_starts=p.get("learning_starts"), batch_size=p.get("batch_size"),
              gamma=p.get("gamma"), train_freq=p.get("train_freq"),
              gradient_steps=p.get("gradient_steps"), tau=p.get("tau"),
              target_update_interval=p.get("target_update_interval"),
              exploration_fraction=p.get("exploration_fraction"),
              exploration_final_eps=p.get("exploration_final_eps"))
    kw = {k: v for k, v in kw.items() if v is not None}
    if "hidden" in p:
        kw["policy_kwargs"] = {"net_arch": list(p["hidden"])}
    if algo == "td3":
        n = env.action_space.shape[0]
        kw["action_noise"] = NormalActionNoise(np.zeros(n), p["action_noise"] * np.ones(n))
    cls = {"dqn": sb3.DQN, "sac": sb3.SAC, "td3": sb3.TD3}[algo]
    return cls("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **kw), env


def sb3_throughput(algo: str, env_id: str, seed: int, learning_steps: int,
                   lib: str = "sb3") -> dict:
    """SB3's (or SBX's) learning-phase rate: wall and CPU time from learning_starts to the
    end (CPU: the process's, as JAX computes on threads of its own)."""
    from stable_baselines3.common.callbacks import BaseCallback

    model, env = sb3_model(algo, env_id, seed, lib=lib)
    jit = SBX_JIT_STEPS if lib == "sbx" else 0  # SBX compiles its step in the first ones
    starts = model.learning_starts + jit
    marks: dict[str, float] = {}

    class Clock(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == starts:
                marks["t0"], marks["c0"] = time.perf_counter(), time.process_time()
            return True

    model.learn(total_timesteps=starts + learning_steps - jit, callback=Clock())
    wall, cpu = time.perf_counter() - marks["t0"], time.process_time() - marks["c0"]
    env.close()
    learning_steps -= jit
    return {"steps_per_s": learning_steps / wall, "cpu_steps_per_s": learning_steps / cpu,
            "torch_threads": {"1": 1} if lib == "sb3" else {}}


def sbx_throughput(python: str, algo: str, env_id: str, seed: int, learning_steps: int) -> dict:
    """SBX's rate, measured by this script in ``python``'s environment (SBX needs JAX, which
    the project's environment does not have): ``python -m venv .venv-sbx &&
    .venv-sbx/bin/pip install sbx-rl "gymnasium[mujoco]" rich``."""
    import subprocess

    out = subprocess.run([python, __file__, "_sbx", algo, env_id, str(seed),
                          str(learning_steps)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def sb3_solve(algo: str, env_id: str, seed: int, ours_preset: bool = False) -> dict:
    """SB3 under the solve rule, with the Zoo's settings or (``ours_preset``) our preset's."""
    from stable_baselines3.common.callbacks import BaseCallback

    from rlfoundations.settings import builtin_presets

    model, env = sb3_model(algo, env_id, seed,
                           builtin_presets(algo)[env_id] if ours_preset else None)
    judge = _common.Judge(env_id, seed, lambda obs: model.predict(obs, deterministic=True)[0],
                          EVAL_EVERY[env_id], target=TARGETS[env_id], episodes=EVAL_EPISODES)

    class SolvedRule(BaseCallback):
        def _on_training_start(self) -> None:
            judge.start()

        def _on_step(self) -> bool:
            judge.after_update(self.num_timesteps)
            return not judge.solved

    model.learn(total_timesteps=SOLVE_BUDGET[env_id], callback=SolvedRule())
    r = judge.result("sb3")
    env.close()
    return {"solved": r.solved, "train_s": r.time_s, "train_cpu_s": r.cpu_s,
            "env_steps": r.env_steps, "eval_mean": r.eval_mean}


# ------------------------------------------------------------------------ ours
def ours_throughput(algo: str, env_id: str, seed: int, learning_steps: int,
                    threads: int | str) -> dict:
    """Our learning-phase rate, from progress.csv: the update rows at learning_starts and at
    the end (train wall time counts collection and updates only)."""
    from rlfoundations import train
    from rlfoundations.runs import read_progress

    starts = zoo(algo, env_id)["learning_starts"]
    with tempfile.TemporaryDirectory() as tmp:
        s = train(algo, env=env_id, seed=seed, preset=str(PRESETS / f"zoo-{algo}-{env_id}.json"),
                  total_timesteps=starts + learning_steps, eval_every=0, eval_episodes=1,
                  torch_threads=threads, run_dir=tmp + "/run", checkpoint_every_s=0,
                  quiet=True)
        rows = read_progress(tmp + "/run", "update")
    at = {r["env_steps"]: r["wall_s"] for r in rows}
    wall = at[s["env_steps"]] - at[starts]
    cpu = s["train_cpu_s"] * wall / s["train_wall_s"]  # the learning phase's share
    return {"steps_per_s": learning_steps / wall, "cpu_steps_per_s": learning_steps / cpu,
            "torch_threads": s["updates_by_torch_threads"]}


def ours_solve(algo: str, env_id: str, seed: int) -> dict:
    from rlfoundations import train

    every = EVAL_EVERY[env_id]
    s = train(algo, env=env_id, seed=seed, eval_every=every, eval_episodes=EVAL_EPISODES,
              steps_per_batch=min(every, 1000), target=TARGETS[env_id],
              stop_when_solved=True, save=False, quiet=True)
    solved = bool(s["solved"])
    return {"solved": solved,
            "train_s": s["solved_at_train_wall_s"] if solved else s["train_wall_s"],
            "env_steps": s["solved_at_env_steps"] if solved else s["env_steps"],
            "train_cpu_s": s["train_cpu_s"], "eval_mean": s["final_eval_mean"]}


# ------------------------------------------------------------------------ running
def runs(args):
    if args.section == "throughput":
        for env_id in args.envs:
            for algo in args.algos:
                for seed in args.seeds:
                    systems = args.systems if seed % 2 == 0 else args.systems[::-1]
                    for system in systems:
                        yield system, f"{algo}:{env_id}", seed, _throughput(
                            system, algo, env_id, seed, args.learning_steps, args.sbx_python)
    else:
        for case in args.cases:
            algo, env_id = case.split(":")
            for seed in args.seeds:
                for system in [s for s in args.systems if s != "ours-1t"]:
                    yield system, case, seed, (
                        (lambda a=algo, e=env_id, s=seed, o=system == "sb3-ours":
                         sb3_solve(a, e, s, o)) if system.startswith("sb3")
                        else (lambda a=algo, e=env_id, s=seed: ours_solve(a, e, s)))


def _throughput(system, algo, env_id, seed, steps, sbx_python=None):
    if system == "sb3":
        return lambda: sb3_throughput(algo, env_id, seed, steps)
    if system == "sbx":
        if sbx_python is None:
            raise SystemExit("the sbx system needs --sbx-python PATH (a Python with sbx-rl)")
        return lambda: sbx_throughput(sbx_python, algo, env_id, seed, steps)
    threads = {"ours-1t": 1, "ours-2t": 2}.get(system, "auto")
    return lambda: ours_throughput(algo, env_id, seed, steps, threads)


def run_section(args) -> None:
    steps = args.learning_steps if args.section == "throughput" else None
    print_tables(_common.run_resumable(Path(args.out), args.section, steps, "case", runs(args)))


def print_tables(results: list[dict]) -> None:
    ok = [r for r in results if "error" not in r]
    for r in results:
        if "error" in r:
            print(f"# failed: {r['system']} {r['case']} seed {r['seed']}: {r['error']}")
    tp = [r for r in ok if r["section"] == "throughput"]
    if tp:
        print("\n| case | system | steps/s (median) | CPU steps/s | vs SB3 (wall) | seeds |")
        print("|---|---|---:|---:|---:|---:|")
        for case in dict.fromkeys(r["case"] for r in tp):
            base = med(r["steps_per_s"] for r in tp if r["case"] == case
                       and r["system"] == "sb3")
            for system in ("ours", "ours-1t", "sb3", "sbx"):
                rs = [r for r in tp if r["case"] == case and r["system"] == system]
                if rs:
                    rate = med(r["steps_per_s"] for r in rs)
                    print(f"| {case} | {system} | {rate:.1f} | "
                          f"{med(r['cpu_steps_per_s'] for r in rs):.1f} | "
                          f"{rate / base:.2f}x | {len(rs)} |")
    sv = [r for r in ok if r["section"] == "solve"]
    if sv:
        print("\n| case | system | median s to solve | median steps | solved | SB3 / ours |")
        print("|---|---|---:|---:|---:|---:|")
        for case in dict.fromkeys(r["case"] for r in sv):
            base = med(r["train_s"] for r in sv if r["case"] == case and r["system"] == "sb3")
            for system in ("ours", "sb3", "sb3-ours"):
                rs = [r for r in sv if r["case"] == case and r["system"] == system]
                if rs:
                    t = med(r["train_s"] for r in rs)
                    print(f"| {case} | {system} | {t:.1f} | {med(r['env_steps'] for r in rs):.0f}"
                          f" | {sum(r['solved'] for r in rs)}/{len(rs)} | {base / t:.1f}x |")


def efficiency(run_dirs: list[str]) -> None:
    """The efficiency table of runs made with ``rlf train`` (see the module's docstring)."""
    print("| run | algo | env | seed | env steps so far | first eval >= the Zoo's PPO score "
          "(env steps / train s) | train CPU s to it | best eval | eval at 1M (the Zoo's "
          "SAC) |")
    print("|---|---|---|---:|---:|---|---:|---:|---|")
    for run in run_dirs:
        config = json.loads((Path(run) / "config.json").read_text())
        algo, env_id = config["algo"], config["env"]
        curve = _common.our_curve(run)
        ppo = _common.ZOO_PPO_SCORE.get(env_id, float("nan"))
        first = next(((n, t) for n, t, e in curve if e >= ppo), None)
        at_1m = [e for n, t, e in curve if n >= 1_000_000]
        sac = _common.ZOO_SAC_SCORE.get(env_id, float("nan"))
        cpu = "-"
        summary_file = Path(run) / "summary.json"
        if first and config.get("stop_when_solved") and config.get("target") == ppo \
                and summary_file.exists():
            summary = json.loads(summary_file.read_text())
            if summary.get("solved_at_env_steps") == summary.get("env_steps") == first[0]:
                cpu = f"{summary['train_cpu_s']:.0f}"
        print(f"| {Path(run).name} | {algo} | {env_id} | {config['seed']} | "
              f"{curve[-1][0] if curve else 0:,} | "
              + (f"{first[0]:,} / {first[1]:.0f} s" if first else f"not yet ({ppo:.0f})")
              + f" | {cpu} | {max((e for _, _, e in curve), default=float('nan')):.0f} | "
              + (f"{at_1m[0]:.0f} ({sac:.0f})" if at_1m else f"- ({sac:.0f})") + " |")


def main() -> None:
    if sys.argv[1:2] == ["_sbx"]:  # one SBX measurement, in SBX's environment
        algo, env_id, seed, steps = sys.argv[2:6]
        print(json.dumps(sb3_throughput(algo, env_id, int(seed), int(steps), lib="sbx")))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("section", choices=["throughput", "solve", "table", "efficiency"])
    parser.add_argument("files", nargs="*", help="RESULTS.json files (table), run "
                                                 "directories (efficiency)")
    parser.add_argument("--algos", nargs="+", default=["sac", "td3"])
    parser.add_argument("--envs", nargs="+", default=["HalfCheetah-v5", "Hopper-v5"])
    parser.add_argument("--cases", nargs="+", default=["dqn:CartPole-v1", "sac:Pendulum-v1",
                                                       "sac:InvertedDoublePendulum-v5"])
    parser.add_argument("--seeds", nargs="+", type=int, default=None)
    parser.add_argument("--learning-steps", type=int, default=20_000)
    parser.add_argument("--systems", nargs="+", default=["ours", "ours-1t", "sb3"],
                        help="ours (its preset), ours-1t / ours-2t (one / two torch threads; "
                             "throughput), sb3 "
                             "(the Zoo's settings), sb3-ours (SB3 with our preset's; solve), "
                             "sbx (SBX, JAX; throughput; needs --sbx-python)")
    parser.add_argument("--sbx-python", default=None,
                        help="a Python whose environment has sbx-rl (for the sbx system)")
    parser.add_argument("--out", default="build/offpolicy.json")
    args = parser.parse_args()
    if args.section == "efficiency":
        efficiency(args.files)
        return
    if args.section == "table":
        results = [r for f in args.files for r in json.loads(Path(f).read_text())["results"]]
        print_tables(results)
        return
    if args.seeds is None:
        args.seeds = [0, 1] if args.section == "throughput" else [0, 1, 2]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    run_section(args)


if __name__ == "__main__":
    main()
