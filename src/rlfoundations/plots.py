"""Learning curves: raw episode returns and their moving average (the lesson's plot).

Figures are built as ``matplotlib.figure.Figure`` objects, never through pyplot, so
importing this module leaves pyplot's backend alone: a notebook's inline plots keep
working after ``train()`` has written its ``learning_curve.png``, and no GUI window opens.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.ticker
import numpy as np
from matplotlib.figure import Figure

from rlfoundations.runs import atomic_write


def new_figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """(fig, axes) as pyplot's subplots gives them, without pyplot (no backend, no state)."""
    fig_kw = {k: kwargs.pop(k) for k in ("figsize", "layout") if k in kwargs}
    fig = Figure(**fig_kw)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def moving_average(x, window: int = 50) -> np.ndarray:
    """m_i = mean(x[max(0, i - window + 1) : i + 1]): the trailing average, defined from i = 0."""
    x = np.asarray(x, dtype=np.float64)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(0, i - window)
    return (c[i] - c[lo]) / (i - lo)


def save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` as a PNG, atomically."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write(path, buf.getvalue())
    return Path(path)


def learning_curve(returns, path: str | Path, window: int = 50, title: str = "",
                   target: float | None = None, evals=()) -> Path:
    """Raw returns (faint) and their ``window``-episode moving average, per episode;
    ``evals``: (episode, mean) of the deterministic evaluations, drawn as points."""
    fig, ax = new_figure(figsize=(10, 4))
    ax.plot(returns, alpha=0.3, label="Raw")
    ax.plot(moving_average(returns, window), label=f"{window}-episode average")
    if len(evals):
        x, y = zip(*evals, strict=True)
        ax.plot(x, y, "o", ms=4, color="C2", label="evaluation (deterministic)")
    if target is not None:
        ax.axhline(target, color="grey", ls="--", lw=1, label=f"target {target:g}")
    ax.set_xlabel("Episode")
    ax.set_ylabel("Total reward")
    ax.set_title(title)
    ax.legend()
    return save_figure(fig, path)


def overlay(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path,
            window: int = 50, xlabel: str = "Env steps", title: str = "") -> Path:
    """Moving averages of several runs on one axis: {label: (x, returns)}."""
    fig, ax = new_figure(figsize=(10, 4))
    for label, (x, returns) in curves.items():
        ax.plot(x, moving_average(returns, window), label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"Return ({window}-episode average)")
    ax.set_title(title)
    ax.legend(fontsize="small")
    return save_figure(fig, path)


def value_plot(V, path: str | Path, title: str = "", grid: tuple[int, int] | None = None,
               labels=None, trace=None, names=None) -> Path:
    """V (S,) drawn as a heatmap on ``grid`` (with ``labels``, e.g. the policy's arrows, in
    the cells) or as bars; with ``trace`` (k+1, S), V_k against k beside it."""
    V = np.asarray(V, dtype=float)
    panels = 2 if trace is not None else 1
    fig, axes = new_figure(1, panels, figsize=(5.5 * panels + 1, 4.5), squeeze=False,
                             layout="constrained")
    ax = axes[0, 0]
    if grid is not None:
        rows, cols = grid
        cells = V[: rows * cols].reshape(rows, cols)
        im = ax.imshow(cells, cmap="viridis")
        fig.colorbar(im, ax=ax, shrink=0.8, label="V(s)")
        lo, hi = np.nanmin(cells), np.nanmax(cells)
        for i in range(rows):
            for j in range(cols):
                s = i * cols + j
                text = f"{cells[i, j]:.2f}" + (f"\n{labels[s]}" if labels is not None else "")
                dark = cells[i, j] < lo + 0.5 * (hi - lo)
                ax.text(j, i, text, ha="center", va="center", fontsize=8,
                        color="white" if dark else "black")
        ax.set_xticks([])
        ax.set_yticks([])
    elif len(V) > 200:  # too many bars to read: the distribution instead
        ax.hist(V, bins=50, color="C0")
        ax.set_xlabel("V(s)")
        ax.set_ylabel("states")
    else:
        ax.bar(np.arange(len(V)), V, color="C0")
        ax.set_xlabel("state")
        ax.set_ylabel("V(s)")
        if names is not None and len(V) <= 30:
            ax.set_xticks(np.arange(len(V)), names, rotation=90 if len(V) > 8 else 0)
    ax.set_title(title)
    if trace is not None:
        trace = np.asarray(trace, dtype=float)
        ax2 = axes[0, 1]
        shown = trace if trace.shape[1] <= 30 else trace[:, :: max(1, trace.shape[1] // 30)]
        ax2.plot(np.arange(len(trace)), shown, lw=1)
        if names is not None and shown is trace and trace.shape[1] <= 10:
            ax2.legend(names, fontsize="small")
        ax2.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax2.set_xlabel("iteration k")
        ax2.set_ylabel("V_k(s)")
        ax2.set_title("the trace, one line per state" + (" (a sample)" if shown is not trace
                                                          else ""))
    return save_figure(fig, path)
