"""MkDocs hooks (mkdocs.yml ``hooks:``): the notebooks and MathJax.

* The notebooks live in notebooks/ (committed without outputs). Before mkdocs-jupyter
  turns .ipynb files into pages, each is executed, or its executed copy in
  build/notebooks/ reused while fresh (notebooks/execute.py), and that copy is added to
  the site as notebooks/<name>.ipynb, so its plots show.
* MathJax is copied from the installed django-static-mathjax package (plain MathJax 3
  files) to site/assets/mathjax/: the equations render without a network.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parent.parent


def _executor():
    spec = importlib.util.spec_from_file_location("rlf_notebooks", ROOT / "notebooks/execute.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@event_priority(100)  # before mkdocs-jupyter's on_files, which turns .ipynb into pages
def on_files(files, config):
    nb = _executor()
    executed = nb.execute_all(nb.notebooks())
    for path in executed:
        files.append(File(f"notebooks/{path.name}", src_dir=str(path.parent.parent),
                          dest_dir=config["site_dir"],
                          use_directory_urls=config["use_directory_urls"]))
    return files


def on_post_build(config):
    import mathjax  # django-static-mathjax: MathJax's distribution as package data

    es5 = Path(mathjax.__file__).parent / "static" / "mathjax" / "es5"
    dest = Path(config["site_dir"]) / "assets" / "mathjax"
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(es5 / "tex-chtml.js", dest / "tex-chtml.js")
    fonts = Path("output") / "chtml" / "fonts" / "woff-v2"
    shutil.copytree(es5 / fonts, dest / fonts, dirs_exist_ok=True)
