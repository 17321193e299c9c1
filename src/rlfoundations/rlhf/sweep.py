"""The beta sweep: reward-model over-optimization, measured against the hidden gold score.

Gao et al. (2022) fine-tune against a proxy reward model and score with a gold one: as
KL(pi_theta || pi_ref) grows, the proxy keeps rising while the gold score rises, peaks and
falls. Here, for each seed, stages 1-3 (pi_ref, the pairs, r_phi) are made once and
stage 4 is run once per beta on them, so the betas differ in nothing else. Per beta, over
the seeds: the final proxy, gold and KL, the peak gold along training, and the gain in gold
over pi_ref with its bootstrap 95% CI (``rlfoundations.stats``). The peak is
that of the SMOOTH-update moving average of the training batches' gold score.

    <out>/sweep.json   settings, per-run results, per-beta summaries
    <out>/sweep.png    proxy and gold against sqrt(KL), and the final gold per beta
    <out>/s<seed>-beta<beta>/   each run's directory (as ``rlf rlhf`` writes it)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from rlfoundations.plots import moving_average
from rlfoundations.rlhf.run import execute, prepare
from rlfoundations.rlhf.settings import SweepSettings
from rlfoundations.runs import write_json
from rlfoundations.stats import compare, summarize

SMOOTH = 20  # updates in the moving average of the curves


def sweep(s: SweepSettings, on_run=None) -> dict:
    """Run the grid seeds x betas; the result that sweep.json holds."""
    s.validate()
    out = Path(s.out)
    runs: list = []
    curves: dict[float, list] = {b: [] for b in s.betas}
    for seed in range(s.seeds):
        base = dataclasses.replace(s.base, seed=seed)
        prepared = prepare(base)
        for beta in s.betas:
            rs = dataclasses.replace(base, beta=beta, run_dir=str(out / f"s{seed}-beta{beta:g}"))
            summary, rows = execute(rs, prepared)
            runs.append(summary)
            curves[beta].append(curve(rows))
            if on_run is not None:
                on_run(summary)
    per_beta = aggregate(s.betas, runs, curves)
    result = {"settings": dataclasses.asdict(s), "per_beta": {f"{b:g}": v
                                                              for b, v in per_beta.items()},
              "runs": runs}
    from rlfoundations.rlhf.plots import sweep_figure

    result["plot"] = str(sweep_figure(
        {b: np.stack(c) for b, c in curves.items()}, per_beta, out / "sweep.png",
        title=f"RLHF miniature: beta sweep, {s.seeds} seeds, {s.base.steps} updates, "
              f"baseline {s.base.baseline}"))
    write_json(out / "sweep.json", result)
    return result


def curve(rows: list[dict]) -> np.ndarray:
    """(steps, 3): the SMOOTH-update moving averages of proxy, gold and KL of a run's rows."""
    return np.stack([moving_average([r[k] for r in rows], SMOOTH)
                     for k in ("proxy", "gold", "kl")], 1)


def aggregate(betas, runs: list[dict], curves: dict[float, list[np.ndarray]]) -> dict:
    """Per beta, over the seeds: the final measures, the smoothed peak gold, the gain."""
    per_beta = {}
    for beta in betas:
        rs = [r for r in runs if r["beta"] == beta]
        after = {k: [r["after"][k] for r in rs] for k in ("proxy", "gold", "kl", "length")}
        ref_gold = [r["before"]["gold"] for r in rs]
        per_beta[beta] = {
            **{k: summarize(v).as_dict() for k, v in after.items()},
            # the peak of the smoothed curve: the max of raw batch means is biased upwards
            "peak_gold": summarize([c[:, 1].max() for c in curves[beta]]).as_dict(),
            "gold_gain": summarize(np.subtract(after["gold"], ref_gold)).as_dict(),
            "vs_ref": compare(after["gold"], ref_gold),
            "ref_gold": float(np.mean(ref_gold))}
    return per_beta
