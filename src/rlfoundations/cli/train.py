"""``rlf train ALGO [OPTIONS]``: the options are the fields of the algorithm's settings class
(``rlfoundations.settings``), with the env's preset as their defaults: ``rlf train ppo --env
Hopper-v5 --help`` shows the values that command runs with (the Hopper preset's), and says
where they come from."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import tyro

from rlfoundations.settings import (
    ALGORITHM_SETTINGS,
    TrainSettings,
    builtin_presets,
    make_settings,
    settings_class,
)

HELP = ("-h", "--help")
EXIT_DIVERGED = 3


@dataclass
class _Resume:
    """Continue a run from its checkpoint to its own budget (its settings: config.json)."""

    resume: str
    """The run directory to continue."""
    quiet: bool = False
    """No progress bar."""
    allow_import: tuple[str, ...] = ()
    """Modules that the run's env id (``module:Env-v0``, from its config.json) may import."""


@dataclass
class _Where:
    """The two settings that pick the defaults (the preset) of all the others."""

    env: str = "CartPole-v1"
    preset: str | None = None


def usage() -> str:
    lines = ["usage: rlf train ALGO [OPTIONS]   (rlf train ALGO --help for its options)",
             "       rlf train --resume RUN_DIR  (continue a run from its checkpoint)", ""]
    for name, cls in ALGORITHM_SETTINGS.items():
        lines.append(f"  {name:<10} {(cls.__doc__ or '').strip().splitlines()[0]}")
    return "\n".join(lines)


def main(argv: list[str], prog: str) -> int:
    if argv and argv[0] in HELP:
        print(usage())
        return 0
    if not argv:
        raise ValueError(f"{prog} needs an algorithm ({', '.join(ALGORITHM_SETTINGS)}) or "
                         f"--resume RUN_DIR; see {prog} --help")
    if argv[0] == "--resume" or argv[0].startswith("--resume="):
        from rlfoundations.envs import allow_import
        from rlfoundations.trainer import resume

        r = tyro.cli(_Resume, args=argv, prog=prog)
        allow_import(list(r.allow_import))
        with _training_errors(r.resume):
            summary = resume(r.resume, quiet=r.quiet)
        return _report(summary, r.resume)
    cls = settings_class(argv[0])
    argv, prog = argv[1:], f"{prog} {argv[0]}"
    # First pass: only --env and --preset (tyro parses them, ignoring the rest), so that the
    # preset for the env supplies the defaults that the options of the second pass override.
    where, _ = tyro.cli(_Where, args=[a for a in argv if a not in HELP], prog=prog,
                        return_unknown_args=True)
    defaults = make_settings(cls, **{k: v for k, v in dataclasses.asdict(where).items()
                                     if v is not None})
    description = f"{(cls.__doc__ or '').strip()}\n\n{defaults_source(cls, where)}"
    settings = tyro.cli(cls, args=argv, prog=prog, default=defaults, description=description)
    from rlfoundations.trainer import Trainer

    trainer = Trainer(settings)  # checks every setting first
    with _training_errors(trainer.run_dir):
        summary = trainer.run()
    return _report(summary, trainer.run_dir)


@contextlib.contextmanager
def _training_errors(run_dir) -> Iterator[None]:
    """An env or a loss that raises while training (a simulator that loses its state, say)
    is one line and exit 2, like bad input; the trainer has saved what was done, and its
    summary.json holds the error (RLF_DEBUG=1: the traceback)."""
    try:
        yield
    except (ValueError, TypeError, OSError, MemoryError, RecursionError):
        raise  # the dispatcher's one line already
    except Exception as exc:
        if os.environ.get("RLF_DEBUG", "").lower() in ("1", "true", "yes"):
            raise
        kept = f"; what it did is kept in {run_dir}/" if run_dir is not None else ""
        first = (str(exc).splitlines() or [""])[0]
        raise ValueError(f"training stopped: {type(exc).__name__}: {first}{kept}") from None


def defaults_source(cls: type[TrainSettings], where: _Where) -> str:
    """The sentence of ``--help`` that says where the defaults it shows come from."""
    builtin = builtin_presets(cls.algo)
    if where.preset is None and where.env in builtin:
        what = f"the built-in {cls.algo} preset for {where.env}"
    elif where.preset is None:
        what = f"the {cls.__name__} defaults ({where.env} has no built-in {cls.algo} preset)"
    elif where.preset == "none":
        what = f"the {cls.__name__} defaults (--preset none)"
    elif where.preset in builtin:
        what = f"the built-in {cls.algo} preset {where.preset}"
    else:
        what = f"those of the preset file {where.preset}"
    return f"The defaults shown are the values this command runs with: {what}."


def _report(summary: dict, run_dir) -> int:
    """Print the summary line; the exit code: 0, 3 diverged, 130 interrupted."""
    print(json.dumps(summary))
    if summary.get("diverged"):
        print(f"rlf: the run diverged at env step {summary['diverged_at_env_steps']} (a "
              "non-finite loss, gradient or parameter); the saved model is the last good "
              f"checkpoint, from env step {summary['model_from_env_steps']}", file=sys.stderr)
        return EXIT_DIVERGED
    if run_dir is not None:  # the files that are there (a plot may have failed, say)
        from rlfoundations.trainer import RUN_FILES

        written = [name for name in RUN_FILES if (Path(run_dir) / name).is_file()]
        print(f"run written to {run_dir}/ ({', '.join(written)})", file=sys.stderr)
    return 130 if summary.get("interrupted") else 0
