"""The RLHF miniature's figures: one run's curves, and the beta sweep (Gao et al. 2022)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from rlfoundations.plots import moving_average, save_figure  # (sets the Agg backend)


def training_curves(rows: list[dict], before: dict, path: str | Path, title: str = "",
                    window: int = 10) -> Path:
    """Proxy r_phi, gold score and KL(pi_theta || pi_ref) of the training batches against
    the update, raw (faint) and a ``window``-step moving average; pi_ref's level dashed."""
    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), layout="constrained")
    for ax, key, label in zip(axes, ("proxy", "gold", "kl"),
                              ("proxy reward r_phi (pi_ref: mean 0, std 1)", "gold score",
                               "KL(pi_theta || pi_ref), nats per completion"), strict=True):
        y = [r[key] for r in rows]
        ax.plot(steps, y, alpha=0.3, color="C0")
        ax.plot(steps, moving_average(y, window), color="C0", label=f"{window}-step average")
        if key in before:
            ax.axhline(before[key], color="grey", ls="--", lw=1, label="pi_ref")
        ax.set_xlabel("update")
        ax.set_title(label, fontsize="medium")
        ax.legend(fontsize="small")
    fig.suptitle(title)
    return save_figure(fig, path)


def sweep_figure(curves: dict[float, np.ndarray], finals: dict[float, dict], path: str | Path,
                 title: str = "") -> Path:
    """Left: proxy and gold against sqrt(KL) along training, one line per beta (mean over
    seeds); right: the final gold score per beta with its 95% CI and pi_ref's level.

    ``curves[beta]``: (seeds, steps, 3) of (proxy, gold, kl), already smoothed;
    ``finals[beta]``: {"gold": Summary dict, "proxy": ..., "kl": ...} and "ref_gold"."""
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 4), layout="constrained")
    for i, (beta, c) in enumerate(sorted(curves.items())):
        m = c.mean(0)
        x = np.sqrt(np.maximum(m[:, 2], 0))
        a1.plot(x, m[:, 0], color=f"C{i}", label=f"beta {beta:g}")
        a2.plot(x, m[:, 1], color=f"C{i}", label=f"beta {beta:g}")
    a1.set_title("proxy r_phi (what is optimized)", fontsize="medium")
    a2.set_title("gold score (what the humans want)", fontsize="medium")
    for ax in (a1, a2):
        ax.set_xlabel("sqrt KL(pi_theta || pi_ref)  (training, mean over seeds)")
        ax.legend(fontsize="small")
    betas = sorted(finals)
    g = [finals[b]["gold"] for b in betas]
    xs = np.arange(len(betas))
    a3.errorbar(xs, [v["mean"] for v in g], yerr=[[v["mean"] - v["ci_low"] for v in g],
                                                  [v["ci_high"] - v["mean"] for v in g]],
                fmt="o-", capsize=4, label="final gold (95% CI over seeds)")
    ref = np.mean([finals[b]["ref_gold"] for b in betas])
    a3.axhline(ref, color="grey", ls="--", lw=1, label="pi_ref")
    a3.set_xticks(xs, [f"{b:g}\nKL {finals[b]['kl']['mean']:.1f}" for b in betas])
    a3.set_xlabel("beta (and the final KL)")
    a3.set_title("gold score at the end of training", fontsize="medium")
    a3.legend(fontsize="small")
    fig.suptitle(title)
    return save_figure(fig, path)
