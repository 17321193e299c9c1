"""The run directory: every file written atomically, and read back.

    runs/<name>/
      config.json          every setting, the algorithm, the seed, package versions
      progress.csv         one row per episode, per update and per evaluation (``kind``)
      summary.json         the result (also printed as one JSON line by ``rlf train``)
      model.safetensors    the policy (and value network) parameters, "policy.<name>", ...
      learning_curve.png   raw returns and their moving average

Atomic: a file is written to a temporary sibling, flushed, then ``os.replace``d over the
target, so a run interrupted at any moment leaves each file either complete or absent.
Models are stored with safetensors: loading a run never unpickles anything.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import stat
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Mapping

    import torch

    from rlfoundations.checkpoint import Stateful

MODEL_FILE = "model.safetensors"
_UMASK = os.umask(0)
os.umask(_UMASK)


def output_file(path: str | os.PathLike[str], option: str) -> Path:
    """A file the user asked for on the command line (``--plot``, ``--gif``, ``-o``): its
    folder must exist (a typo must not create ``/nonexistent/dir``), and it must not be a
    folder itself; one line naming ``option`` otherwise."""
    path = Path(path)
    if str(path) in ("", "."):
        raise ValueError(f"{option}: give a file path")
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder, not a file")
    if not path.parent.is_dir():
        raise ValueError(f"{option} {path}: the folder {path.parent} does not exist")
    return path


_KINDS = ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
          (stat.S_ISFIFO, "a FIFO (a named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def file_kind(path: str | os.PathLike[str]) -> str | None:
    """What ``path`` is, from ``os.stat`` (nothing is opened: opening a FIFO to read blocks
    until someone writes to it): "a regular file", "a directory", "a FIFO (a named pipe)",
    "a character device" (``/dev/null``), ...; None when nothing is there."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return None
    return next((kind for test, kind in _KINDS if test(mode)), "not a regular file")


def regular_file(path: str | os.PathLike[str], missing: str) -> Path:
    """``path``, if it is a regular file to read: FileNotFoundError(``missing``) when nothing
    is there, else ValueError "PATH: is a directory, not a regular file" (a FIFO, a
    device, ...)."""
    path = Path(path)
    kind = file_kind(path)
    if kind is None:
        raise FileNotFoundError(missing)
    if kind != "a regular file":
        raise ValueError(f"{path}: is {kind}, not a regular file")
    return path


def atomic_write(path: str | os.PathLike[str], data: bytes | str) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual mode
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(path)  # a full disk fails in write(), which names no file
        raise


def fresh_dir(root: str | Path, name: str) -> Path:
    """``root/<name>-<YYYYmmdd-HHMMSS>``, with -2, -3, ... appended while that exists."""
    import time

    base = Path(root) / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    return path


def clean_json(obj):
    """JSON has no NaN or inf: they become null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean_json(v) for v in obj]
    return obj


def write_json(path: str | Path, obj) -> None:
    atomic_write(path, json.dumps(clean_json(obj), indent=2) + "\n")


def read_json(path: str | Path) -> dict:
    """A JSON file of a run (config.json, summary.json); one line naming it when it is
    missing, not a regular file, not UTF-8 or not JSON."""
    path = Path(path)
    missing = f"{path} not found: is {path.parent} a run directory?"
    try:
        return json.loads(regular_file(path, missing).read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(missing) from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                         f"offset {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply") from None


class ProgressLog:
    """progress.csv: rows kept in memory, the whole file rewritten atomically on flush."""

    def __init__(self, path: str | Path | None, columns: list[str]):
        self.path = None if path is None else Path(path)
        self.columns = columns
        self.rows: list[dict] = []

    def add(self, **row) -> None:
        self.rows.append(row)

    def flush(self) -> None:
        if self.path is None:
            return
        buf = io.StringIO()
        writer = csv.DictWriter(buf, self.columns, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: _fmt(v) for k, v in row.items()})
        atomic_write(self.path, buf.getvalue())


def _fmt(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


# The columns every progress.csv has (the trainer's episode columns); the others are the
# algorithm's metrics and the evaluations', all numbers.
PROGRESS_COLUMNS = ("kind",)
"""The column every progress.csv has (training runs, RLHF runs: each adds its own)."""


def read_progress(run_dir: str | Path, kind: str | None = None) -> list[dict]:
    """The rows of a run's progress.csv (numbers parsed; an empty cell is NaN), optionally
    of one ``kind``. A file that is not what a run writes (not UTF-8, not CSV, a column
    missing, a row of another length, text where a number belongs) is one ValueError that
    names it and the line."""
    path = regular_file(Path(run_dir) / "progress.csv",
                        f"{Path(run_dir) / 'progress.csv'} not found: is {run_dir} a run "
                        "directory?")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                         f"offset {exc.start}); not a progress.csv that a run wrote") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    rows = []
    try:
        header = reader.fieldnames or []
        missing = [c for c in PROGRESS_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"{path}: no column {missing[0]!r} in its header; not a "
                             "progress.csv that a run wrote")
        for row in reader:
            if None in row or None in row.values():
                raise ValueError(f"{path}, line {reader.line_num}: {len(header)} columns in "
                                 "the header, another number in this row")
            if kind is None or row["kind"] == kind:
                rows.append({k: _parse(v, k, path, reader.line_num) for k, v in row.items()})
    except csv.Error as exc:
        raise ValueError(f"{path}, line {reader.line_num}: not CSV ({exc})") from None
    return rows


def _parse(v: str, column: str, path: Path, line: int):
    """A cell of progress.csv: ``kind`` stays text, the rest are numbers (empty: NaN)."""
    if column == "kind":
        return v
    if v == "":
        return float("nan")
    try:
        return int(v)
    except ValueError:
        try:
            return float(v)
        except ValueError:
            raise ValueError(f"{path}, line {line}: {column} is {v[:40]!r}, not a number"
                             ) from None


def save_modules(path: str | Path, parts: Mapping[str, Stateful | None]) -> None:
    """The state dicts of ``parts`` in one safetensors file, keys "<part>.<key>"
    (``checkpoint.state_tensors``): networks ("policy.net.0.weight") and normalizers
    ("obs_norm.mean": the observation statistics); a part that is None is left out.

    Shared tensors (a shared trunk) are stored under each name as separate copies.
    """
    from safetensors.torch import save as st_save  # here: the tabular side never needs torch

    from rlfoundations.checkpoint import state_tensors

    atomic_write(path, st_save({k: v.contiguous() for k, v in state_tensors(parts).items()}))


def load_modules(path: str | Path, modules: dict[str, torch.nn.Module]
                 ) -> dict[str, torch.Tensor]:
    """Load the networks saved by ``save_modules`` into ``modules`` (strict); returns every
    tensor of the file (the normalizers' too)."""
    from safetensors.torch import load as st_load

    from rlfoundations.checkpoint import TensorMismatch, load_state_tensors

    path = regular_file(path, f"{path} not found")
    try:
        tensors = st_load(path.read_bytes())
    except Exception as exc:  # safetensors raises its own error type on a damaged file
        raise ValueError(f"{path}: not a readable safetensors file ({exc})") from None
    for name, m in modules.items():
        try:
            load_state_tensors({name: m}, tensors)
        except TensorMismatch as exc:  # a tensor of another dtype than the network's
            raise ValueError(f"{path}: {exc}") from None
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()
            raise ValueError(f"{path}: the {name} parameters do not match the network that "
                             f"config.json describes ({' '.join(first[1:2]) or first[0]})"
                             ) from None
    return tensors
