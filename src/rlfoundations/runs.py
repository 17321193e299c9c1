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
    path = Path(path)
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} not found: is {path.parent} a run directory?") from None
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


def read_progress(run_dir: str | Path, kind: str | None = None) -> list[dict]:
    """The rows of a run's progress.csv (numbers parsed), optionally of one ``kind``."""
    path = Path(run_dir) / "progress.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {run_dir} a run directory?")
    rows = []
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if kind is None or row.get("kind") == kind:
                rows.append({k: _parse(v) for k, v in row.items()})
    return rows


def _parse(v: str):
    if v == "":
        return float("nan")
    try:
        return int(v)
    except ValueError:
        try:
            return float(v)
        except ValueError:
            return v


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

    from rlfoundations.checkpoint import load_state_tensors

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    try:
        tensors = st_load(path.read_bytes())
    except Exception as exc:  # safetensors raises its own error type on a damaged file
        raise ValueError(f"{path}: not a readable safetensors file ({exc})") from None
    for name, m in modules.items():
        try:
            load_state_tensors({name: m}, tensors)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()
            raise ValueError(f"{path}: the {name} parameters do not match the network that "
                             f"config.json describes ({' '.join(first[1:2]) or first[0]})"
                             ) from None
    return tensors
