"""The ``rlf`` command line.

A small dispatcher picks the command from the first words of argv; each command parses
its own options with tyro from a typed settings dataclass, whose field docstrings are
its ``--help``. Bad input (ValueError, TypeError, an option tyro cannot parse) and every
OS error (a read-only or full disk, a path that is a file: OSError, and MemoryError or
RecursionError from a user's file) become one line on stderr and exit code 2, with no
traceback (set RLF_DEBUG=1 to see it). A closed stdout (``rlf ... | head -1``) is not an
error: exit 0, quietly.

Exit codes: 0 ok; 1 a sweep or experiment finished with failed trials; 2 bad input or an
OS error; 3 a training run diverged; 130 interrupted (Ctrl-C).

The command modules import nothing heavy at module level (torch, gymnasium and matplotlib
are imported inside the functions that need them), so ``rlf mdp ...`` and ``rlf --help``
never load torch (tests/test_mdp_cli.py checks it).
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence

from rlfoundations.cli import demo, evaluate, experiment, mdp, plot, report, rlhf, td, train, tune
from rlfoundations.settings import ALGORITHM_SETTINGS

Command = Callable[[list[str], str], int]

# command words -> (function(argv, prog) -> exit code, one-line help)
COMMANDS: dict[tuple[str, ...], tuple[Command, str]] = {
    ("mdp", "list"): (mdp.list_main, "list the built-in tabular MDPs"),
    ("mdp", "solve"): (mdp.solve_main,
                       "solve or evaluate a tabular MDP (built-in name or JSON file)"),
    ("train",): (train.main,
                 f"train an algorithm: rlf train {'|'.join(ALGORITHM_SETTINGS)}"),
    ("eval",): (evaluate.main, "evaluate a saved run (and record a GIF)"),
    ("plot",): (plot.main, "overlay the learning curves of runs"),
    ("demo",): (demo.main, "the main job: train CartPole until solved"),
    ("experiment", "variance"): (
        experiment.variance_main,
        "exercise 2: REINFORCE with and without return normalization, many seeds"),
    ("experiment", "gradient-variance"): (
        experiment.gradient_main, "measure the variance of policy-gradient estimators"),
    ("sweep",): (experiment.sweep_main, "a grid of settings x seeds, local or on Ray"),
    ("tune",): (tune.main, "tune an algorithm's settings with Optuna; the best as a preset"),
    ("report",): (report.main, "runs in rliable's terms: IQM, optimality gap, P(X > Y), "
                               "performance profiles"),
    ("td",): (td.main, "tabular TD learning (SARSA, Q-learning, TD(lambda), ...) against "
                       "the exact answers"),
    ("rlhf",): (rlhf.main, "exercise 4: RLHF in miniature, end to end"),
    ("rlhf", "sweep"): (rlhf.sweep_main,
                        "exercise 4: the beta sweep (reward-model over-optimization)"),
}

USER_ERRORS = (ValueError, TypeError)
HELP = ("-h", "--help")


class ParseError(ValueError):
    """tyro's error box, as one line."""


def _one_line(box: str, prog: str) -> str:
    """The message of tyro's error box (a title, the error, its help, separators).

    "Error parsing --tol: could not convert string to float: 'abc'", "Unrecognized options:
    --methd; perhaps you meant --method", "Missing from rlf mdp solve: NAME|FILE"."""
    sections: list[list[str]] = [[]]
    for raw in box.splitlines():
        line = raw.strip()
        if not line or line[0] in "╭╰+":  # top and bottom (rich draws ASCII off a tty)
            continue
        inner = line.strip("│|").strip()
        if inner and set(inner) <= set("─├┤-+ "):
            sections.append([])
        elif inner:
            sections[-1].append(inner)
    if not any(x.strip()[:1] in ("╭", "+") for x in box.splitlines()) and len(sections) > 1:
        sections = sections[1:]  # no border (not a terminal): the title is a section of its own
    first = sections[0] or ["cannot parse the options"]
    text = f"{first[0]} {first[1]}" if first[0].endswith(":") and len(first) > 1 else (
        " ".join(first))
    for section in sections[1:]:
        if section and section[0].startswith("Perhaps you meant") and len(section) > 1:
            text += f"; perhaps you meant {section[1].split()[0]}"
    return f"{' '.join(text.split())} (see {prog} --help)"


@contextlib.contextmanager
def _tyro_one_line() -> Iterator[None]:
    """While a command runs, tyro's parse errors (a box of 5 to 13 lines) become one
    ParseError; ``--help`` keeps its full output. tyro.cli is wrapped here, once, so that
    every command module gets it without changing how it calls tyro."""
    import tyro

    original = tyro.cli

    def cli(*args, **kwargs):
        argv = kwargs.get("args") or []
        if any(a in HELP for a in argv):
            return original(*args, **kwargs)
        buf = io.StringIO()
        try:
            with contextlib.redirect_stderr(buf):
                result = original(*args, **kwargs)
        except SystemExit as exc:
            if exc.code in (0, None):
                raise
            raise ParseError(_one_line(buf.getvalue(), str(kwargs.get("prog", "rlf")))
                             ) from None
        sys.stderr.write(buf.getvalue())  # warnings of a successful parse
        return result

    tyro.cli = cli
    try:
        yield
    finally:
        tyro.cli = original


def _os_error(exc: OSError) -> str:
    """``<what> (<path>)``: "Read-only file system (runs/x/config.json)"."""
    what = exc.strerror or str(exc) or type(exc).__name__
    paths = [str(p) for p in (exc.filename, exc.filename2) if p is not None]
    return f"{what} ({', '.join(paths)})" if paths else what


def _stdout_closed() -> int:
    """``rlf ... | head -1``: the reader left; not an error. Point stdout at devnull so the
    interpreter's final flush does not fail too (as the Python docs on SIGPIPE advise)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 0


def _debug() -> bool:
    return os.environ.get("RLF_DEBUG", "").lower() in ("1", "true", "yes")


def _usage(prefix: tuple[str, ...] = ()) -> str:
    lines = ["usage: rlf COMMAND [OPTIONS]   (rlf COMMAND --help for its options)", ""]
    for words, (_, text) in COMMANDS.items():
        if words[: len(prefix)] == prefix:
            lines.append(f"  rlf {' '.join(words):<16} {text}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    if argv is not None:
        return _main(list(argv))
    # The program itself (rlf, python -m rlfoundations): a Ctrl-C that comes after the
    # command has dealt with one (a run saving its files, then its report) must not kill
    # the process by the signal while the interpreter shuts down (exit -2, not 130).
    try:
        code = _main(sys.argv[1:])
    except KeyboardInterrupt:  # a second one while the first was being reported
        code = 130
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the command is over: its code stands
    return code


def _main(args: list[str]) -> int:
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    for n in (2, 1):
        words = tuple(args[:n])
        if words in COMMANDS:
            func = COMMANDS[words][0]
            return _run(func, args[n:], "rlf " + " ".join(words))
    prefix = tuple(args[:1])
    known = any(w[:1] == prefix for w in COMMANDS)
    if known and len(args) > 1 and args[1] in HELP:  # rlf mdp --help: its commands
        print(_usage(prefix))
        return 0
    what = " ".join(args[:2]) if known else args[0]
    print(f"rlf: error: unknown command {what!r}\n\n{_usage(prefix if known else ())}",
          file=sys.stderr)
    return 2


def _run(func: Command, argv: list[str], prog: str) -> int:
    message = None
    try:
        with _tyro_one_line():
            code = int(func(argv, prog) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the handlers
        return code
    except BrokenPipeError:
        return _stdout_closed()
    except KeyboardInterrupt:
        print("rlf: interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as exc:
        if _debug():
            raise
        message = str(exc)
    except OSError as exc:  # a read-only or full disk, a path that is a file, ...
        if _debug():
            raise
        message = _os_error(exc)
    except MemoryError:
        if _debug():
            raise
        message = "out of memory (an input too large to fit?)"
    except RecursionError:
        if _debug():
            raise
        message = "an input nested too deeply to read"
    print(f"rlf: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
