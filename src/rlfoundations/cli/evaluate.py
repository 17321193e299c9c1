"""``rlf eval RUN_DIR [--episodes 20] [--gif out.gif [--gif-size W H]]``."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from typing import Annotated

import tyro
from annotated_types import Ge, Le

from rlfoundations.settings import EnvCount, Seed, check

Pixels = Annotated[int, Ge(16), Le(4096)]


@dataclass
class EvalSettings:
    """Evaluate a run's saved policy (deterministic: argmax, or the Gaussian mean)."""

    run_dir: Annotated[str, tyro.conf.Positional]
    """The run directory written by `rlf train`."""
    episodes: EnvCount = 20
    """Evaluation episodes (one env each, at most 4096)."""
    seed: Seed = 12345
    """Seed of the evaluation envs."""
    gif: str | None = None
    """Also record one episode as a GIF at this path (real speed; the camera follows a robot)."""
    gif_size: tuple[Pixels, Pixels] | None = None
    """GIF width and height in pixels (None: the env's own, 480 480 for the MuJoCo robots)."""
    json: bool = False
    """Print one JSON object instead of a sentence."""
    allow_import: tuple[str, ...] = ()
    """Modules that the run's env id (``module:Env-v0``, from its config.json) may import."""


def main(argv: list[str], prog: str) -> int:
    from rlfoundations.envs import allow_import
    from rlfoundations.evaluate import Evaluator, load_policy, record_gif
    from rlfoundations.runs import output_file

    s = check(tyro.cli(EvalSettings, args=argv, prog=prog))
    if s.gif is not None:
        output_file(s.gif, "--gif")
    allow_import(list(s.allow_import))
    policy, config = load_policy(s.run_dir)
    evaluator = Evaluator(policy, config["env"], s.episodes, s.seed)
    returns = evaluator()
    evaluator.close()
    result = {"env": config["env"], "episodes": s.episodes, "mean": float(returns.mean()),
              "std": float(returns.std()), "min": float(returns.min()),
              "max": float(returns.max())}
    if s.gif:
        gif = record_gif(policy, config["env"], s.gif, seed=s.seed, size=s.gif_size)
        path, total = gif.path, gif.episode_return
        result |= {"gif": str(path), "gif_return": total}
        width, height = gif.size
        print(f"wrote {path}: {gif.frames} frames, {width}x{height}, in {gif.seconds:.1f} s",
              file=sys.stderr)
    if s.json:
        print(json.dumps(result))
    else:
        print(f"{config['env']}: mean return {result['mean']:.2f} +- {result['std']:.2f} over "
              f"{s.episodes} episodes (min {result['min']:.1f}, max {result['max']:.1f})")
        if s.gif:
            print(f"GIF of one episode (return {total:.1f}) written to {path}")
    return 0
