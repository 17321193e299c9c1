"""The ``rlf`` command line.

A small dispatcher picks the command from the first words of argv; each command parses
its own options with tyro from a typed settings dataclass, whose field docstrings are
its ``--help``. Bad input (ValueError, TypeError, FileNotFoundError) becomes one line on
stderr and exit code 2, with no traceback (set RLF_DEBUG=1 to see it).

The command modules import nothing heavy at module level (torch, gymnasium and matplotlib
are imported inside the functions that need them), so ``rlf mdp ...`` and ``rlf --help``
never load torch (tests/test_mdp_cli.py checks it).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence

from rlfoundations.cli import demo, evaluate, experiment, mdp, plot, rlhf, train

Command = Callable[[list[str], str], int]

# command words -> (function(argv, prog) -> exit code, one-line help)
COMMANDS: dict[tuple[str, ...], tuple[Command, str]] = {
    ("mdp", "list"): (mdp.list_main, "list the built-in tabular MDPs"),
    ("mdp", "solve"): (mdp.solve_main,
                       "solve or evaluate a tabular MDP (built-in name or JSON file)"),
    ("train",): (train.main, "train an on-policy algorithm: rlf train reinforce|a2c|ppo"),
    ("eval",): (evaluate.main, "evaluate a saved run (and record a GIF)"),
    ("plot",): (plot.main, "overlay the learning curves of runs"),
    ("demo",): (demo.main, "the main job: train CartPole until solved"),
    ("experiment", "variance"): (
        experiment.variance_main,
        "exercise 2: REINFORCE with and without return normalization, many seeds"),
    ("experiment", "gradient-variance"): (
        experiment.gradient_main, "measure the variance of policy-gradient estimators"),
    ("sweep",): (experiment.sweep_main, "a grid of settings x seeds, local or on Ray"),
    ("rlhf",): (rlhf.main, "exercise 4: RLHF in miniature, end to end"),
    ("rlhf", "sweep"): (rlhf.sweep_main,
                        "exercise 4: the beta sweep (reward-model over-optimization)"),
}

USER_ERRORS = (ValueError, TypeError, FileNotFoundError, IsADirectoryError, NotADirectoryError)


def _usage(prefix: tuple[str, ...] = ()) -> str:
    lines = ["usage: rlf COMMAND [OPTIONS]   (rlf COMMAND --help for its options)", ""]
    for words, (_, text) in COMMANDS.items():
        if words[: len(prefix)] == prefix:
            lines.append(f"  rlf {' '.join(words):<16} {text}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    for n in (2, 1):
        words = tuple(args[:n])
        if words in COMMANDS:
            func = COMMANDS[words][0]
            try:
                return int(func(args[n:], "rlf " + " ".join(words)) or 0)
            except USER_ERRORS as exc:
                if os.environ.get("RLF_DEBUG", "").lower() in ("1", "true", "yes"):
                    raise
                print(f"rlf: error: {exc}", file=sys.stderr)
                return 2
            except KeyboardInterrupt:
                print("rlf: interrupted", file=sys.stderr)
                return 130
    prefix = tuple(args[:1])
    known = any(w[:1] == prefix for w in COMMANDS)
    what = " ".join(args[:2]) if known else args[0]
    print(f"rlf: error: unknown command {what!r}\n\n{_usage(prefix if known else ())}",
          file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
