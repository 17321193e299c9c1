"""The README's picture: our PPO's evaluations over env steps on Hopper-v5 and HalfCheetah-v5.

Reads the recorded benchmark results (benchmarks/results/2026-12-18/, written by
`mujoco.py robot` and `mujoco.py throughput`) and draws, per env, every seed's curve of
deterministic 10-episode evaluations (ours, built-in preset, 1M steps), the RL Zoo's
published 1M-step PPO score, and Stable-Baselines3's evaluations at the 100k steps that
the throughput section runs (the Zoo's settings; no SB3 run went to 1M on that machine).

    python benchmarks/plot_readme.py                 # writes docs/img/readme_curves.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from matplotlib.figure import Figure

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "2026-12-18"
ZOO = {"Hopper-v5": 2410, "HalfCheetah-v5": 5819}  # rl-baselines3-zoo, PPO, v3, 1M steps


def load(pattern: str) -> list[dict]:
    """Every result record in the files of RESULTS matching ``pattern``."""
    return [r for f in sorted(RESULTS.glob(pattern))
            for r in json.loads(f.read_text())["results"]]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", default=str(HERE.parent / "docs" / "img" / "readme_curves.png"))
    args = ap.parse_args(argv)
    robot = load("robot-*.json")
    sb3 = [r for pattern in ("throughput-hopper.json", "throughput-halfcheetah.json")
           for r in load(pattern) if r["system"] == "sb3"]  # one torch thread, as the Zoo's
    fig = Figure(figsize=(9, 3.4), dpi=110, layout="constrained")
    for ax, (env, target) in zip(fig.subplots(1, 2), ZOO.items(), strict=True):
        for r in sorted((r for r in robot if r["env"] == env), key=lambda r: r["seed"]):
            steps, _, evals = zip(*r["curve"], strict=True)
            ax.plot([s / 1e6 for s in steps], evals, lw=1.2, label=f"ours, seed {r['seed']}")
        ax.axhline(target, color="0.3", ls="--", lw=1, label=f"RL Zoo's 1M score ({target})")
        pts = [r["eval_mean"] for r in sb3 if r["env"] == env]
        ax.plot([0.1] * len(pts), pts, "kx", ms=7, mew=1.5,
                label="SB3 (the Zoo's settings) at 100k")
        ax.set_title(f"PPO on {env}")
        ax.set_xlabel("env steps (millions)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.axes[0].set_ylabel("deterministic evaluation (10 episodes)")
    fig.savefig(args.out)
    print(args.out)


if __name__ == "__main__":
    main()
