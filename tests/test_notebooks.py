"""The lesson's notebooks: committed without outputs, and each runs top to bottom.

The tests execute them at the small size (RLF_NOTEBOOK_SIZE=small: smaller budgets, the
same cells), which leaves the executed copies in build/small/notebooks/
(notebooks/execute.py); `make test`'s documentation build renders those instead of
executing them again. `make docs` and `make notebooks` run them at full size.
"""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("rlf_notebooks", ROOT / "notebooks/execute.py")
nbexec = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = nbexec
_spec.loader.exec_module(nbexec)

NOTEBOOKS = nbexec.notebooks()


def test_the_lesson_has_its_notebooks():
    assert [p.name[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04", "05", "06", "07", "08"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_notebook_is_stripped(path):
    nb = json.loads(path.read_text(encoding="utf-8"))
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code, f"{path.name} has no code cell"
    dirty = [i for i, c in enumerate(nb["cells"])
             if c["cell_type"] == "code" and (c["outputs"] or c["execution_count"] is not None)]
    assert not dirty, (f"{path.name}: cells {dirty} have outputs or execution counts; "
                       "run `python notebooks/execute.py --strip`")
    assert nb["metadata"]["kernelspec"]["name"] == "python3"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path):
    out = nbexec.execute(path, force=True, size="small")
    assert out == ROOT / "build" / "small" / "notebooks" / path.name
    nb = json.loads(out.read_text(encoding="utf-8"))
    outputs = [o for c in nb["cells"] if c["cell_type"] == "code" for o in c["outputs"]]
    assert not [o for o in outputs if o["output_type"] == "error"]
    # every notebook draws at least one plot, shown inline (not lost to a non-GUI backend)
    assert any("image/png" in o.get("data", {}) for o in outputs), f"{path.name}: no plot"
    meta = nb["metadata"]["rlfoundations"]
    assert meta == {"source_key": nbexec.source_key(path, "small"), "size": "small"}


def test_the_kernel_is_told_the_size(monkeypatch, tmp_path):
    """The size reaches the kernel as RLF_NOTEBOOK_SIZE (the notebooks read it there), and
    a small copy is written beside the full ones, never over them."""
    import nbclient

    seen = []

    class Client:
        def __init__(self, nb, **kwargs):
            self.nb = nb

        def execute(self, **kwargs):
            seen.append(kwargs["env"][nbexec.SIZE_VAR])
            return self.nb

    monkeypatch.setattr(nbclient, "NotebookClient", Client)
    monkeypatch.setattr(nbexec, "EXECUTED", tmp_path / "build" / "notebooks")
    monkeypatch.setattr(nbexec, "ROOT", tmp_path)
    monkeypatch.setenv(nbexec.SIZE_VAR, "small")
    path = NOTEBOOKS[0]
    small = nbexec.execute(path, force=True)  # the size from the environment
    full = nbexec.execute(path, force=True, size="full")
    assert seen == ["small", "full"]
    assert small == tmp_path / "build" / "small" / "notebooks" / path.name
    assert full == tmp_path / "build" / "notebooks" / path.name
    keys = {json.loads(p.read_text(encoding="utf-8"))["metadata"]["rlfoundations"]["source_key"]
            for p in (small, full)}
    assert keys == {nbexec.source_key(path, "small"), nbexec.source_key(path)}
    assert len(keys) == 2  # a small copy is never fresh for the full size


def test_a_size_other_than_full_or_small_is_refused(monkeypatch):
    monkeypatch.setenv(nbexec.SIZE_VAR, "tiny")
    with pytest.raises(ValueError, match=r"RLF_NOTEBOOK_SIZE='tiny': expected one of full, small"):
        nbexec.size_from_env()
    monkeypatch.setenv(nbexec.SIZE_VAR, "")
    assert nbexec.size_from_env() == "full"
