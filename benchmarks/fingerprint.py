"""Fingerprints of every algorithm and preset: a hash of the parameters and the logged
metrics after a few updates, to show that a change computes the same numbers.

    python benchmarks/fingerprint.py --out before.json       # on the old commit
    python benchmarks/fingerprint.py --compare before.json   # on the new one

Each case trains a few updates with the preset's settings (budget cut to a few rollouts,
one evaluation episode at the end), then hashes every module's state dict, the progress
rows (wall-clock columns left out) and the final evaluation. A seeded run reproduces on one
kind of CPU, not across kinds: compare files made on the same machine
(``torch.backends.cpu.get_cpu_capability()`` is recorded).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys

import _path  # noqa: F401  (this folder last on sys.path)
import numpy as np
import torch

from rlfoundations.settings import builtin_presets
from rlfoundations.trainer import Trainer, settings_for

UPDATES = 3
TIME_COLUMNS = {"wall_s"}


def cases() -> list[tuple[str, str]]:
    """(algo, env): CartPole for every algorithm, then every built-in preset."""
    out = [(algo, "CartPole-v1") for algo in ("reinforce", "a2c", "ppo")]
    for algo in ("reinforce", "a2c", "ppo"):
        out += [(algo, env) for env in builtin_presets(algo) if (algo, env) not in out]
    return out


def short_budget(algo: str, env: str) -> dict:
    s = settings_for(algo, env=env)
    if algo == "reinforce":
        return {"episodes": UPDATES * s.episodes_per_update}
    return {"total_timesteps": UPDATES * s.n_steps * s.num_envs}


def fingerprint(algo: str, env: str) -> dict:
    trainer = Trainer(settings_for(algo, env=env, save=False, quiet=True, eval_every=0,
                                   eval_episodes=1, **short_budget(algo, env)))
    summary = trainer.run()
    h = hashlib.sha256()
    for name, module in sorted(trainer.agent.modules().items()):
        for key, value in sorted(module.state_dict().items()):
            h.update(f"{name}.{key}".encode())
            h.update(value.detach().cpu().contiguous().numpy().tobytes())
    params = h.hexdigest()[:16]
    rows = [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in trainer.log.rows]
    metrics = hashlib.sha256(json.dumps(rows, sort_keys=True, default=_json).encode())
    return {"params": params, "metrics": metrics.hexdigest()[:16],
            "updates": summary.get("env_steps"), "eval": summary["final_eval_mean"]}


def _json(x):
    if isinstance(x, float | np.floating) and not math.isfinite(x):
        return str(x)
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", help="write the fingerprints to this JSON file")
    p.add_argument("--compare", help="compare with the fingerprints in this JSON file")
    p.add_argument("--only", nargs="*", help="only these algo:env cases")
    args = p.parse_args()
    result = {"cpu": torch.backends.cpu.get_cpu_capability(), "cases": {}}
    for algo, env in cases():
        key = f"{algo}:{env}"
        if args.only and key not in args.only:
            continue
        result["cases"][key] = fingerprint(algo, env)
        print(key, result["cases"][key], flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    if args.compare:
        with open(args.compare) as f:
            old = json.load(f)
        if old["cpu"] != result["cpu"]:
            sys.exit(f"{args.compare} was made on {old['cpu']}, this is {result['cpu']}")
        diff = [k for k, v in result["cases"].items() if old["cases"].get(k) != v]
        for k in diff:
            print(f"DIFFERENT {k}: {old['cases'].get(k)} -> {result['cases'][k]}")
        print(f"{len(result['cases']) - len(diff)} of {len(result['cases'])} the same")
        sys.exit(1 if diff else 0)


if __name__ == "__main__":
    main()
