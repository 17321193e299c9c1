"""``rlf plot RUN_DIR... [--window 50] [-o curves.png]``: learning curves overlaid."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from rlfoundations.settings import Count, check


@dataclass
class PlotSettings:
    """Overlay the moving-average learning curves of one or more runs."""

    run_dirs: Annotated[tuple[str, ...], tyro.conf.Positional]
    """Run directories written by `rlf train`."""
    window: Count = 50
    """Moving-average window, in episodes (>= 1)."""
    output: Annotated[str, tyro.conf.arg(aliases=["-o"])] = "curves.png"
    """Where to write the PNG."""
    x: Literal["env_steps", "episode", "wall_s"] = "env_steps"
    """The x axis."""


def main(argv: list[str], prog: str) -> int:
    from rlfoundations.plots import overlay
    from rlfoundations.runs import output_file, read_json, read_progress

    s = check(tyro.cli(PlotSettings, args=argv, prog=prog))
    output_file(s.output, "--output")
    if not s.run_dirs:
        raise ValueError("give at least one run directory")
    curves = {}
    for run in s.run_dirs:
        rows = read_progress(run, kind="episode")
        if not rows:
            raise ValueError(f"{run}: progress.csv has no episodes yet")
        config = read_json(Path(run) / "config.json")
        label = f"{config.get('algo', '?')} {config.get('env', '?')} s{config.get('seed', '?')}"
        if label in curves:
            label = f"{label} ({Path(run).name})"
        curves[label] = (np.array([r[s.x] for r in rows], dtype=float),
                         np.array([r["return"] for r in rows], dtype=float))
    path = overlay(curves, s.output, s.window, xlabel=s.x.replace("_", " "))
    print(f"wrote {path}")
    return 0
