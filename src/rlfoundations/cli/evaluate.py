"""``rlf eval RUN_DIR [--episodes 20] [--gif out.gif]``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Annotated

import tyro

from rlfoundations.settings import Count, Seed, check


@dataclass
class EvalSettings:
    """Evaluate a run's saved policy (deterministic: argmax, or the Gaussian mean)."""

    run_dir: Annotated[str, tyro.conf.Positional]
    """The run directory written by `rlf train`."""
    episodes: Count = 20
    """Evaluation episodes."""
    seed: Seed = 12345
    """Seed of the evaluation envs."""
    gif: str | None = None
    """Also record one episode as an animated GIF at this path."""
    json: bool = False
    """Print one JSON object instead of a sentence."""


def main(argv: list[str], prog: str) -> int:
    from rlfoundations.evaluate import Evaluator, load_policy, record_gif

    s = check(tyro.cli(EvalSettings, args=argv, prog=prog))
    policy, config = load_policy(s.run_dir)
    evaluator = Evaluator(policy, config["env"], s.episodes, s.seed)
    returns = evaluator()
    evaluator.close()
    result = {"env": config["env"], "episodes": s.episodes, "mean": float(returns.mean()),
              "std": float(returns.std()), "min": float(returns.min()),
              "max": float(returns.max())}
    if s.gif:
        path, total = record_gif(policy, config["env"], s.gif, seed=s.seed)
        result |= {"gif": str(path), "gif_return": total}
    if s.json:
        print(json.dumps(result))
    else:
        print(f"{config['env']}: mean return {result['mean']:.2f} +- {result['std']:.2f} over "
              f"{s.episodes} episodes (min {result['min']:.1f}, max {result['max']:.1f})")
        if s.gif:
            print(f"GIF of one episode (return {total:.1f}) written to {path}")
    return 0
