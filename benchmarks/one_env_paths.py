"""The one-env collector against its reference, side by side: CPU us per step.

    python benchmarks/one_env_paths.py [--repeats 8]

``Collector._one_env_steps`` against ``Collector._batched_steps``: 512-step rollouts of
Hopper-v5 at the Zoo's settings (the policy and normalizer of that preset, lean env).
benchmarks/fast_paths.py measures what it wins end to end.

Each repeat times both in turn (interleaved); the table shows medians of this thread's CPU
time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import _path  # noqa: F401  (before any import of mujoco: benchmarks/mujoco.py would shadow it)

from rlfoundations.trainer import Trainer, settings_for


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=8)
    args = ap.parse_args(argv)
    s = settings_for("ppo", env="Hopper-v5", preset=str(_path.HERE / "presets" /
                     "zoo-ppo-Hopper-v5.json"), save=False, quiet=True, eval_episodes=1)
    col = Trainer(s).collector
    times: dict[str, list[float]] = {k: [] for k in ("one_env", "batched")}
    for _ in range(args.repeats):
        for name, f in (("one_env", col._one_env_steps), ("batched", col._batched_steps)):
            start = time.thread_time()
            b = f(512)
            times[name].append((time.thread_time() - start) / b.num_steps * 1e6)
    m = {k: statistics.median(v) for k, v in times.items()}
    print("| path | fast (us/step) | reference (us/step) |\n|---|---:|---:|")
    print(f"| Hopper-v5 collection | {m['one_env']:.0f} | {m['batched']:.0f} |")


if __name__ == "__main__":
    main()
