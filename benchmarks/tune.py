"""rlf tune's targets: does a tune of at most an hour find settings that beat the shipped
preset on new seeds, and what does the tuner itself cost?

    python benchmarks/tune.py run [--env Pendulum-v1] [--minutes 60] [--out build/tune-bench]
                                  [--tune-only]
        1. rlf tune ppo on the env at the preset's budget, TPE + median pruner, one seed per
           trial (0), until --minutes have passed (no new trial after that);
        2. the best trial's best.json and the shipped preset, each trained on 5 new seeds
           (1000-1004, never a trial's), as one sweep;
        3. their scores (the mean of the last 3 evaluations of 20 episodes) compared in
           rliable's terms (rlf report): the mean difference tuned - shipped with its
           stratified bootstrap 95% interval, P(tuned > shipped), the IQMs;
        4. the tuner's time (sampling, pruning, storage: tune.json) against the trials'
           training time.
        Everything lands in --out; results.json holds the figures (--tune-only: step 1
        alone, its summary with the tuner's time printed and in --out/tune/tune.json).
    python benchmarks/tune.py evaluate [--env ...] [--out ...]
        Steps 2 to 4 alone, on the tune in --out (one stopped early: its trials so far).
    python benchmarks/tune.py seeds --best BEST.json [--seeds 1000-1009] [--out ...]
        Step 2 alone on given settings: BEST.json and the shipped preset on those seeds, into
        --out/tuned and --out/shipped (the runs the notebook's report reads), models and
        checkpoints left out.
    python benchmarks/tune.py overhead [--finished 150] [--trials 20]
        The tuner's own time a trial, no training: a study of --finished finished trials
        (30% complete with 10 evaluations, the rest pruned after 3 or 4), then --trials more,
        each asked and told by the driver (its PPO Pendulum-v1 search space) and reported
        by a worker's reporter 4 times, in one process; seconds a trial, driver and worker.
    python benchmarks/tune.py random-scores
        The mean return of uniformly random actions over 100 episodes per env (the "random"
        column of rlfoundations/presets/reference_scores.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import _path  # noqa: F401  (the repository's src/ on sys.path)

SEEDS = range(1000, 1005)
LAST = 3


def random_scores(envs: list[str], episodes: int = 100) -> dict[str, float]:
    import gymnasium as gym
    import numpy as np

    out = {}
    for env_id in envs:
        env = gym.make(env_id)
        env.action_space.seed(0)
        returns = []
        for ep in range(episodes):
            env.reset(seed=ep)
            done, total = False, 0.0
            while not done:
                _, r, term, trunc, _ = env.step(env.action_space.sample())
                total += float(r)
                done = term or trunc
            returns.append(total)
        out[env_id] = round(float(np.mean(returns)), 3)
        print(f"{env_id}: {out[env_id]}", flush=True)
    return out


def _settings(env: str, out: Path, workers: int, trials: int, minutes: float,
              budget: int | None):
    from rlfoundations.experiments.tune import TuneSettings
    from rlfoundations.settings import PPOSettings, load_preset

    preset = load_preset(PPOSettings, env, None)
    budget = budget or int(preset.get("total_timesteps", 100_000))
    return TuneSettings(algo="ppo", env=env, trials=trials, budget=budget,
                        eval_every=max(1, budget // 10), eval_episodes=20, last=LAST,
                        workers=workers, out=str(out / "tune"), timeout=60 * minutes)


def run(env: str, minutes: float, out: Path, workers: int, trials: int,
        budget: int | None = None, evaluate_after: bool = True) -> dict:
    from rlfoundations.experiments.tune import tune

    s = _settings(env, out, workers, trials, minutes, budget)
    t0 = time.perf_counter()
    summary = tune(s, progress=False)
    tune_s = time.perf_counter() - t0
    print(json.dumps({k: summary[k] for k in ("trials", "states", "best_value",
                                              "tuner_overhead", "tuner_driver_s",
                                              "tuner_worker_s", "trials_train_wall_s")}),
          flush=True)
    if not evaluate_after:
        return summary
    return evaluate(s, out, summary, tune_s, minutes)


def evaluate(s, out: Path, summary: dict | None = None, tune_s: float = float("nan"),
             minutes: float = float("nan")) -> dict:
    """Steps 2 to 4 on the tune in ``out/tune`` (also one that was stopped early: its
    trials so far)."""
    from rlfoundations.experiments.report import report
    from rlfoundations.experiments.sweep import make_jobs, run_jobs
    from rlfoundations.experiments.tune import Tuner
    from rlfoundations.trainer import versions

    if summary is None:
        tuner = Tuner(s)
        tuner.write_tables()
        summary = tuner.summary(float("nan"))
    env, workers, budget, eval_every = s.env, s.workers, s.budget, s.eval_every
    best = out / "tune" / "best.json"
    evaluation = {"eval_every": eval_every, "eval_episodes": 20, "total_timesteps": budget}
    jobs = (make_jobs("ppo", [{}], SEEDS, out / "eval" / "tuned",
                      {"env": env, "preset": str(best.resolve()), **evaluation})
            + make_jobs("ppo", [{}], SEEDS, out / "eval" / "shipped", {"env": env,
                                                                       **evaluation}))
    t1 = time.perf_counter()
    run_jobs(jobs, out / "eval", workers, progress=False)
    eval_s = time.perf_counter() - t1
    r = report([f"tuned={out / 'eval' / 'tuned'}", f"shipped={out / 'eval' / 'shipped'}"],
               last=LAST, reps=20_000, plot=out / "profiles.png")
    comparison = r.comparisons["tuned > shipped"]
    results = {
        "env": env, "budget": budget, "minutes": minutes, "workers": workers,
        "tune_wall_s": round(tune_s, 1), "eval_wall_s": round(eval_s, 1),
        "trials": summary["trials"], "states": summary["states"],
        "best_trial": summary["best_trial"], "best_objective": summary["best_value"],
        "best_settings": summary["best_settings"], "importances": summary["importances"],
        "tuner_overhead": summary["tuner_overhead"],
        "tuner_s": summary["tuner_driver_s"] + summary["tuner_worker_s"],
        "trials_train_wall_s": summary["trials_train_wall_s"],
        "raw_mean": {g: v["raw_mean_by_env"][env] for g, v in r.groups.items()},
        "iqm_normalized": {g: v["iqm"] for g, v in r.groups.items()},
        "mean_difference_normalized": comparison["mean_difference"],
        "probability_of_improvement": comparison["probability_of_improvement"],
        "beats_preset": comparison["mean_difference"][1] > 0,
        "machine": {"cpus": os.cpu_count(), "load_avg_1m_at_end": os.getloadavg()[0],
                    "processor": platform.processor() or platform.machine()},
        "versions": versions(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))
    return results


def seeds(env: str, best: Path, seed_range: range, out: Path, workers: int,
          budget: int | None = None) -> None:
    """best.json and the shipped preset trained on ``seed_range``, then only their small
    files (progress.csv, summary.json, config.json) kept: what a report reads."""
    import shutil

    from rlfoundations.experiments.sweep import make_jobs, run_jobs
    from rlfoundations.settings import PPOSettings, load_preset

    budget = budget or int(load_preset(PPOSettings, env, None).get("total_timesteps",
                                                                   100_000))
    evaluation = {"eval_every": max(1, budget // 10), "eval_episodes": 20,
                  "total_timesteps": budget}
    jobs = (make_jobs("ppo", [{}], seed_range, out / "tuned",
                      {"env": env, "preset": str(best), **evaluation})
            + make_jobs("ppo", [{}], seed_range, out / "shipped", {"env": env, **evaluation}))
    t0 = time.perf_counter()
    run_jobs(jobs, out, workers, progress=False)
    print(f"{len(jobs)} runs in {time.perf_counter() - t0:.0f} s", flush=True)
    keep = {"progress.csv", "summary.json", "config.json"}
    for job in jobs:
        for f in Path(job.run_dir).iterdir():
            if f.name not in keep:
                shutil.rmtree(f) if f.is_dir() else f.unlink()


def overhead(finished: int, trials: int, out: Path) -> dict:
    import random
    import shutil

    import optuna

    from rlfoundations.experiments.tune import Tuner, TuneSettings, _suggest

    shutil.rmtree(out, ignore_errors=True)
    s = TuneSettings(algo="ppo", env="Pendulum-v1", trials=10**6, budget=100_000,
                     eval_every=10_000, eval_episodes=20, workers=2, out=str(out))
    tuner = Tuner(s)
    rng = random.Random(0)
    states = optuna.trial.TrialState
    for _ in range(finished):
        trial = tuner.study.ask()
        trial.set_user_attr("settings", {k: _suggest(trial, k, spec)
                                         for k, spec in tuner.space.items()})
        n = 10 if rng.random() < 0.3 else rng.choice([3, 4])
        for step in range(1, n + 1):
            trial.report(-1000 + 800 * rng.random(), step)
        if n == 10:
            tuner.study.tell(trial, -500 + 300 * rng.random())
        else:
            tuner.study.tell(trial, state=states.PRUNED)
    driver = worker = 0.0
    for _ in range(trials):
        t0 = time.perf_counter()
        job = tuner.more()[0]
        driver += time.perf_counter() - t0
        for step in range(1, 5):  # a trial pruned at its 4th evaluation at the latest
            try:
                job.on_eval(step * 10_000, -900.0 + step)
            except optuna.TrialPruned:
                break
        worker += job.on_eval.seconds
        t0 = time.perf_counter()
        tuner.done(job, {"error": "TrialPruned: benchmark", "run_dir": job.run_dir,
                         "train_wall_s": 30.0})
        driver += time.perf_counter() - t0
    result = {"finished": finished, "trials": trials,
              "driver_s_per_trial": round(driver / trials, 4),
              "worker_s_per_trial": round(worker / trials, 4),
              "load_avg_1m": os.getloadavg()[0]}
    print(json.dumps(result), flush=True)
    return result


def _seed_range(text: str) -> range:
    first, _, last = text.partition("-")
    return range(int(first), int(last or first) + 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--env", default="Pendulum-v1")
    r.add_argument("--minutes", type=float, default=60.0)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--trials", type=int, default=1000)
    r.add_argument("--out", type=Path, default=Path("build/tune-bench"))
    r.add_argument("--budget", type=int, default=None, help="env steps per run (default: "
                   "the preset's)")
    r.add_argument("--tune-only", action="store_true", help="step 1 and its overhead "
                   "alone (no new seeds)")
    e = sub.add_parser("evaluate", help="steps 2-4 on the tune already in --out")
    e.add_argument("--env", default="Pendulum-v1")
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--out", type=Path, default=Path("build/tune-bench"))
    e.add_argument("--budget", type=int, default=None)
    e.add_argument("--trials", type=int, default=1000)
    e.add_argument("--minutes", type=float, default=60.0)
    d = sub.add_parser("seeds", help="best.json and the shipped preset on new seeds")
    d.add_argument("--env", default="Pendulum-v1")
    d.add_argument("--best", type=Path, required=True)
    d.add_argument("--seeds", type=_seed_range, default=range(1000, 1010),
                   help="FIRST-LAST (default 1000-1009)")
    d.add_argument("--workers", type=int, default=2)
    d.add_argument("--out", type=Path, default=Path("build/tune-seeds"))
    d.add_argument("--budget", type=int, default=None)
    o = sub.add_parser("overhead", help="the tuner's time a trial, without training")
    o.add_argument("--finished", type=int, default=150)
    o.add_argument("--trials", type=int, default=20)
    o.add_argument("--out", type=Path, default=Path("build/tune-overhead"))
    s = sub.add_parser("random-scores")
    s.add_argument("--envs", nargs="+", default=[
        "CartPole-v1", "Acrobot-v1", "MountainCar-v0", "Pendulum-v1", "HalfCheetah-v5",
        "Hopper-v5", "Walker2d-v5", "Swimmer-v5", "Ant-v5"])
    a = p.parse_args()
    if a.cmd == "run":
        run(a.env, a.minutes, a.out, a.workers, a.trials, a.budget, not a.tune_only)
    elif a.cmd == "overhead":
        overhead(a.finished, a.trials, a.out)
    elif a.cmd == "seeds":
        seeds(a.env, a.best, a.seeds, a.out, a.workers, a.budget)
    elif a.cmd == "evaluate":
        evaluate(_settings(a.env, a.out, a.workers, a.trials, a.minutes, a.budget), a.out,
                 minutes=a.minutes)
    else:
        print(json.dumps(random_scores(a.envs)))


if __name__ == "__main__":
    main()
