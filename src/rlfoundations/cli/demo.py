"""``rlf demo``: the main job: REINFORCE on CartPole-v1 until solved, then its curve and GIF."""

from __future__ import annotations

import json

from rich.console import Console


def main(argv: list[str], prog: str) -> int:
    from rlfoundations.evaluate import record_gif
    from rlfoundations.trainer import Trainer, settings_for

    if argv:
        raise ValueError(f"{prog} takes no options (got {' '.join(argv)}); "
                         "use `rlf train reinforce --help` for a configurable run")
    console = Console(stderr=True)
    console.print("[bold]REINFORCE on CartPole-v1[/] (the lesson's algorithm and settings), "
                  "until a 20-episode deterministic evaluation reaches 475")
    settings = settings_for("reinforce", env="CartPole-v1", seed=0, episodes=3000,
                            eval_every=2000, stop_when_solved=True)
    trainer = Trainer(settings)
    summary = trainer.run()
    print(json.dumps(summary))
    run = trainer.run_dir
    assert run is not None  # save is on
    if summary.get("interrupted"):
        console.print(f"interrupted; what was done is in {run}")
        return 130
    gif = record_gif(trainer.agent.policy, "CartPole-v1", run / "episode.gif", seed=1)
    verdict = "solved" if summary["solved"] else "not solved"
    console.print(f"{verdict} after {summary['env_steps']:,} env steps, "
                  f"{summary['train_wall_s']:.1f} s of training")
    console.print(f"learning curve: {run / 'learning_curve.png'}")
    console.print(f"episode GIF:    {gif.path} (return {gif.episode_return:.0f})")
    console.print(f"evaluate again: rlf eval {run} --episodes 100")
    return 0 if summary["solved"] else 1
