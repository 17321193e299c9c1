"""The lesson's notebooks: committed without outputs, and each runs top to bottom.

Executing a notebook leaves its executed copy in build/notebooks/ (notebooks/execute.py),
which the documentation build then renders instead of executing it again.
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
    out = nbexec.execute(path, force=True)
    nb = json.loads(out.read_text(encoding="utf-8"))
    outputs = [o for c in nb["cells"] if c["cell_type"] == "code" for o in c["outputs"]]
    assert not [o for o in outputs if o["output_type"] == "error"]
    # every notebook draws at least one plot, shown inline (not lost to a non-GUI backend)
    assert any("image/png" in o.get("data", {}) for o in outputs), f"{path.name}: no plot"
    assert nb["metadata"]["rlfoundations"]["source_key"] == nbexec.source_key(path)
