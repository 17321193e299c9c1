"""Why a HalfCheetah-v5 evaluation falls short: does the cheetah flip onto its back?

For each trained run given, plays deterministic episodes (the policy's mean action, clipped
to the bounds, observations normalized with the run's frozen statistics, as ``rlf eval``
does) and prints per episode the return, whether the torso pitched past pi/2 (rooty, qpos[2];
on its back it sits near pi) and at which step, and the mean forward velocity of the first
and last 200 steps. A flipped cheetah crawls at about 1.4 m/s where a running one makes 6 to
7, so one flip costs the episode 2000 to 3000.

    ../.venv/bin/python halfcheetah_flips.py RUN_DIR [RUN_DIR ...] [--episodes 10]
"""

from __future__ import annotations

import argparse
import math

import _path  # noqa: F401  (before any import of mujoco: benchmarks/mujoco.py would shadow it)
import gymnasium as gym
import numpy as np
import torch

from rlfoundations.evaluate import frozen_transform, load_policy


def episodes(run_dir: str, n: int, seed: int = 10_000) -> list[dict]:
    policy, _ = load_policy(run_dir)
    normalize = frozen_transform(policy)
    env = gym.make("HalfCheetah-v5")
    low, high = env.action_space.low, env.action_space.high
    out = []
    for ep in range(n):
        obs, _ = env.reset(seed=seed + ep)
        ret, pitch, velocity = 0.0, [], []
        done = False
        while not done:
            o = obs[None] if normalize is None else normalize(obs[None])
            with torch.no_grad():
                mean = policy(torch.as_tensor(o, dtype=torch.float32)).numpy()[0]
            obs, r, terminated, truncated, info = env.step(np.clip(mean, low, high))
            ret += float(r)
            pitch.append(abs(float(env.unwrapped.data.qpos[2])))
            velocity.append(float(info["x_velocity"]))
            done = terminated or truncated
        over = np.flatnonzero(np.asarray(pitch) > math.pi / 2)
        out.append({"return": ret, "flipped_at": int(over[0]) if over.size else None,
                    "v_first": float(np.mean(velocity[:200])),
                    "v_last": float(np.mean(velocity[-200:]))})
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=10)
    args = ap.parse_args()
    for run in args.runs:
        eps = episodes(run, args.episodes)
        flipped = [e for e in eps if e["flipped_at"] is not None]
        kept = [e["return"] for e in eps if e["flipped_at"] is None]
        print(f"{run}: mean {np.mean([e['return'] for e in eps]):.0f}, "
              f"{len(flipped)}/{len(eps)} flipped"
              + (f", unflipped mean {np.mean(kept):.0f}" if kept else ""))
        for i, e in enumerate(eps):
            where = "-" if e["flipped_at"] is None else f"step {e['flipped_at']}"
            print(f"  episode {i}: return {e['return']:7.0f}  flipped {where:>9}  "
                  f"velocity {e['v_first']:.1f} -> {e['v_last']:.1f}")


if __name__ == "__main__":
    main()
