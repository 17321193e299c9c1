"""``rlf train reinforce|a2c|ppo [OPTIONS]``: the options are the algorithm's settings."""

from __future__ import annotations

import json
import sys

import tyro


def _scan(argv: list[str], flag: str) -> str | None:
    """The value given to ``flag`` in argv (``--flag X`` or ``--flag=X``), if any."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


def _main(algo: str, argv: list[str], prog: str) -> int:
    from rlfoundations.trainer import Trainer, algorithm, settings_for

    cls = algorithm(algo)[1]
    # The preset for --env (or --preset) supplies the defaults the options then override.
    early = {k: v for k, v in (("env", _scan(argv, "--env")),
                               ("preset", _scan(argv, "--preset"))) if v is not None}
    defaults = settings_for(algo, **early)
    settings = tyro.cli(cls, args=argv, prog=prog, default=defaults,
                        description=(cls.__doc__ or "").strip())
    settings.validate()
    trainer = Trainer(algo, settings)
    summary = trainer.run()
    print(json.dumps(summary))
    if trainer.run_dir is not None:
        print(f"run written to {trainer.run_dir}/ (config.json, progress.csv, summary.json, "
              "model.safetensors, learning_curve.png)", file=sys.stderr)
    return 130 if summary.get("interrupted") else 0


def reinforce_main(argv: list[str], prog: str) -> int:
    return _main("reinforce", argv, prog)


def a2c_main(argv: list[str], prog: str) -> int:
    return _main("a2c", argv, prog)


def ppo_main(argv: list[str], prog: str) -> int:
    return _main("ppo", argv, prog)


__all__ = ["a2c_main", "ppo_main", "reinforce_main"]
