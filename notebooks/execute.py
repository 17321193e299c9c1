"""Execute the lesson's notebooks; keep the executed copies in build/notebooks/.

    python notebooks/execute.py            # execute every notebook whose copy is stale
    python notebooks/execute.py 03 04      # only these (by name prefix)
    python notebooks/execute.py --force    # execute all, stale or not
    python notebooks/execute.py --strip    # clear outputs and counts of the committed ones
    RLF_NOTEBOOK_SIZE=small python notebooks/execute.py   # the test suite's small run

The notebooks are committed without outputs. An executed copy is reused while its key
matches: a hash of the notebook's cells and of every source file of the package, so a
change to either executes the notebook again. The tests (tests/test_notebooks.py) execute
them through ``execute``; the documentation build (docs/hooks.py) then renders the copies
they left, or executes the stale ones itself.

Two sizes: ``full``, the notebook as written, and ``small``, which the tests run to check
that every cell runs. The kernel gets the size in ``RLF_NOTEBOOK_SIZE``, and a notebook
with a costly budget (episodes, seeds, steps) reads it and takes a smaller one. A small copy
goes to build/small/notebooks/ and its key names the size, so it is never shown for a
full one: ``make docs`` renders full copies, ``make test``'s site check the small ones.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
EXECUTED = ROOT / "build" / "notebooks"
PACKAGE = ROOT / "src" / "rlfoundations"
CELL_TIMEOUT_S = 300
SIZE_VAR = "RLF_NOTEBOOK_SIZE"
SIZES = ("full", "small")


def size_from_env() -> str:
    """The size ``RLF_NOTEBOOK_SIZE`` asks for: ``full`` (the default, also when empty) or
    ``small``."""
    size = os.environ.get(SIZE_VAR) or "full"
    if size not in SIZES:
        raise ValueError(f"{SIZE_VAR}={size!r}: expected one of {', '.join(SIZES)}")
    return size


def executed_dir(size: str = "full") -> Path:
    """Where the executed copies of this size go: build/notebooks/ for full ones."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
    return EXECUTED if size == "full" else ROOT / "build" / size / "notebooks"


def notebooks() -> list[Path]:
    """The committed notebooks, in lesson order (their names start with the part number)."""
    return sorted(NOTEBOOKS.glob("[0-9][0-9]-*.ipynb"))


def source_key(path: Path, size: str = "full") -> str:
    """Hash of the notebook's cell sources, of the package's source files and of the size
    (a full copy's key has no size in it, as before there were sizes)."""
    h = hashlib.sha256()
    if size != "full":
        h.update(b"size\0" + size.encode() + b"\0")
    nb = json.loads(path.read_text(encoding="utf-8"))
    for cell in nb["cells"]:
        src = cell["source"]
        h.update(cell["cell_type"].encode() + b"\0" + "".join(src).encode() + b"\0")
    for f in sorted(PACKAGE.rglob("*")):
        if f.suffix in (".py", ".json") and "__pycache__" not in f.parts:
            h.update(str(f.relative_to(PACKAGE)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def _fresh(path: Path, key: str) -> bool:
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))["metadata"]
    except (OSError, ValueError, KeyError):
        return False
    return meta.get("rlfoundations", {}).get("source_key") == key


def execute(path: Path, force: bool = False, size: str | None = None) -> Path:
    """Execute ``path`` top to bottom (unless its executed copy is fresh); the copy's path.

    ``size``: ``full`` or ``small`` (default: ``RLF_NOTEBOOK_SIZE``, else full). A cell that
    raises fails with nbclient's CellExecutionError, which names the cell.
    """
    import nbclient
    import nbformat

    path = Path(path)
    size = size_from_env() if size is None else size
    executed = executed_dir(size)
    out = executed / path.name
    key = source_key(path, size)
    if not force and _fresh(out, key):
        return out
    nb = nbformat.read(path, as_version=4)
    env_backend = os.environ.pop("MPLBACKEND", None)  # let ipykernel pick the inline one
    env = {**os.environ, SIZE_VAR: size}
    # jupyter_client installs Python's SIGINT handler where it finds SIGINT ignored (a suite
    # started in the background): put back what this process had
    sigint = signal.getsignal(signal.SIGINT)
    try:
        with tempfile.TemporaryDirectory(prefix="rlf-notebook-") as cwd:
            nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                    resources={"metadata": {"path": cwd}}).execute(env=env)
    finally:
        if env_backend is not None:
            os.environ["MPLBACKEND"] = env_backend
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, sigint)
    nb.metadata["rlfoundations"] = {"source_key": key, "size": size}
    executed.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=executed, prefix=f".{out.name}.", suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        nbformat.write(nb, f)
    os.replace(tmp, out)
    return out


def execute_all(paths: list[Path], force: bool = False, workers: int = 2,
                size: str | None = None) -> list[Path]:
    """Execute several notebooks, ``workers`` kernels at a time."""
    size = size_from_env() if size is None else size
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda p: execute(p, force, size), paths))


def strip(path: Path) -> bool:
    """Clear outputs and execution counts in place; whether anything changed."""
    text = path.read_text(encoding="utf-8")
    nb = json.loads(text)
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            cell["outputs"], cell["execution_count"] = [], None
        cell.get("metadata", {}).pop("execution", None)
    nb["metadata"].pop("widgets", None)
    new = json.dumps(nb, indent=1, ensure_ascii=False) + "\n"
    if new != text:
        path.write_text(new, encoding="utf-8")
    return new != text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="name prefixes, e.g. 01 (default: all)")
    parser.add_argument("--force", action="store_true", help="execute even if fresh")
    parser.add_argument("--strip", action="store_true", help="strip outputs in place")
    args = parser.parse_args(argv)
    paths = [p for p in notebooks()
             if not args.names or any(p.name.startswith(n) for n in args.names)]
    if not paths:
        print(f"no notebook matches {' '.join(args.names)}", file=sys.stderr)
        return 2
    if args.strip:
        for p in paths:
            print(("stripped " if strip(p) else "clean    ") + p.name)
        return 0
    try:
        size = size_from_env()
    except ValueError as err:
        print(f"execute.py: error: {err}", file=sys.stderr)
        return 2
    for p in paths:
        t = time.perf_counter()
        out = execute(p, args.force, size)
        print(f"{time.perf_counter() - t:6.1f} s  {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
