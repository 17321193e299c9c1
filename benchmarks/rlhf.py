"""The RLHF miniature: the time of ``rlf rlhf``, its effect at the default beta, the
baselines' gradient variance, and the beta sweep (reward-model over-optimization).

    .venv/bin/python benchmarks/rlhf.py [--seeds 5] [--quick] [--json PATH]

1. ``rlf rlhf --seed s`` (otherwise no flags: the command a learner types) in a subprocess
   per seed, in a scratch folder; wall time of the whole command (python start included),
   and from its summary.json the gold score before and after, the KL, r_phi's accuracy and
   the gradient variance of each baseline at pi_ref and at the final pi_theta. One extra
   run of seed 0 with ``--torch-threads 2`` right after the default 1 (side by side; on a
   shared 2-core machine it was 4x to 9x slower, so only once).
2. The baselines as training arms: for each seed one pi_ref and r_phi, then fine-tuning with
   baseline none, mean and rloo (default settings otherwise).
3. The beta sweep (``rlf rlhf sweep``'s defaults), its plot copied to docs/img/rlhf_sweep.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from rlfoundations.rlhf.run import execute, prepare
from rlfoundations.rlhf.settings import RLHFSettings, SweepSettings
from rlfoundations.rlhf.sweep import sweep
from rlfoundations.stats import compare, summarize

ROOT = Path(__file__).resolve().parent.parent
RLF = str(Path(sys.executable).parent / "rlf")
console = Console(width=160)


def ci(x, digits=2) -> str:
    s = summarize(x)
    return f"{s.mean:.{digits}f} [{s.ci_low:.{digits}f}, {s.ci_high:.{digits}f}]"


def timed_cli(seed: int, scratch: Path, threads: int = 1) -> tuple[float, dict]:
    t0 = time.perf_counter()
    out = subprocess.run([RLF, "rlhf", "--seed", str(seed), "--quiet",
                          *(["--torch-threads", str(threads)] if threads != 1 else [])],
                         cwd=scratch, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    line = json.loads(out.stdout.strip().splitlines()[-1])
    return wall, json.loads((Path(scratch) / line["run_dir"] / "summary.json").read_text())


def part1(seeds: int, scratch: Path) -> dict:
    walls, walls2, summaries = [], [], []
    for seed in range(seeds):
        w, summary = timed_cli(seed, scratch)
        w2 = timed_cli(seed, scratch, threads=2)[0] if seed == 0 else float("nan")
        walls.append(w)
        walls2.append(w2)
        summaries.append(summary)
        console.print(f"seed {seed}: {w:.1f} s (2 threads {w2:.1f} s), gold "
                      f"{summary['before']['gold']:+.2f} -> {summary['after']['gold']:+.2f}, "
                      f"KL {summary['after']['kl']:.2f}")
    t = Table(title=f"rlf rlhf (no flags but --seed), {seeds} seeds", title_justify="left")
    for col in ("", *(f"seed {s}" for s in range(seeds)), "median"):
        t.add_column(col, justify="right")
    stages = {"wall s, whole command (1 thread)": walls, "wall s, --torch-threads 2": walls2,
              "  pretrain pi_ref s": [s["pi_ref"]["wall_s"] for s in summaries],
              "  reward model s": [s["reward_model"]["wall_s"] for s in summaries],
              "  fine-tune s": [s["finetune_wall_s"] for s in summaries],
              "  in-process total s": [s["total_wall_s"] for s in summaries]}
    for name, xs in stages.items():
        t.add_row(name, *(f"{x:.1f}" for x in xs), f"{np.nanmedian(xs):.1f}")
    console.print(t)
    before = [s["before"]["gold"] for s in summaries]
    after = [s["after"]["gold"] for s in summaries]
    t = Table(title="at the default settings (beta 0.05, RLOO k = 4, 150 updates); mean "
              "\\[bootstrap 95% CI] over seeds", title_justify="left")
    for col in ("measure", "pi_ref", "pi_theta (after)"):
        t.add_column(col, justify="right")
    for key in ("proxy", "gold", "kl", "length"):
        t.add_row(key, ci([s["before"][key] for s in summaries]),
                  ci([s["after"][key] for s in summaries]))
    gains = np.subtract(after, before)
    c = compare(after, before)
    console.print(t)
    console.print(f"gold gain after - before: {ci(gains)}; Cohen's d {c['cohens_d']:.1f}; "
                  f"Welch p {c['welch_p']:.2g}; r_phi held-out accuracy "
                  f"{ci([s['rm_heldout_accuracy'] for s in summaries], 3)}, gold ceiling "
                  f"{ci([s['rm_gold_ceiling'] for s in summaries], 3)}")
    t = Table(title="gradient variance E||g - E g||^2 per completion (ratio to none), mean "
              "over seeds", title_justify="left")
    for col in ("baseline", "at pi_ref", "ratio", "at the final pi_theta", "ratio"):
        t.add_column(col, justify="right")
    for b in ("none", "mean", "rloo"):
        cells = []
        for where in ("at_ref", "at_final"):
            v = [s["gradient_variance"][where][b]["total_variance"] for s in summaries]
            v0 = [s["gradient_variance"][where]["none"]["total_variance"] for s in summaries]
            cells += [f"{np.mean(v):.3g}", f"{np.mean(np.divide(v, v0)):.2f}"]
        t.add_row(b, *cells)
    console.print(t)
    return {"walls": walls, "walls_2threads": walls2, "summaries": summaries,
            "gold_gain": summarize(gains).as_dict(), "compare": c}


def part2(seeds: int) -> dict:
    out = {b: [] for b in ("none", "mean", "rloo")}
    for seed in range(seeds):
        base = RLHFSettings(seed=seed, quiet=True, save=False, probe_sequences=0)
        prep = prepare(base)
        for b in out:
            summary, rows = execute(dataclasses.replace(base, baseline=b), prep)
            out[b].append({"gold": summary["after"]["gold"], "proxy": summary["after"]["proxy"],
                           "kl": summary["after"]["kl"],
                           "grad_norm": float(np.mean([r["grad_norm"] for r in rows]))})
    t = Table(title=f"baselines as training arms (default settings), {seeds} seeds; mean "
              "\\[95% CI]", title_justify="left")
    for col in ("baseline", "final proxy", "final gold", "final KL", "mean grad norm"):
        t.add_column(col, justify="right")
    for b, rs in out.items():
        t.add_row(b, *(ci([r[k] for r in rs]) for k in ("proxy", "gold", "kl", "grad_norm")))
    console.print(t)
    return out


def part3(seeds: int, scratch: Path) -> dict:
    s = SweepSettings(seeds=seeds, out=str(scratch / "sweep"))
    result = sweep(s)
    t = Table(title=f"beta sweep: {seeds} seeds, {s.base.steps} updates, baseline "
              f"{s.base.baseline}; mean \\[95% CI] over seeds", title_justify="left")
    for col in ("beta", "final proxy", "final gold", "peak gold (training)", "final KL",
                "final length"):
        t.add_column(col, justify="right")
    for beta, r in result["per_beta"].items():
        t.add_row(beta, *(f"{r[k]['mean']:.2f} [{r[k]['ci_low']:.2f}, {r[k]['ci_high']:.2f}]"
                          for k in ("proxy", "gold", "peak_gold", "kl", "length")))
    console.print(t)
    img = ROOT / "docs" / "img" / "rlhf_sweep.png"
    shutil.copyfile(result["plot"], img)
    console.print(f"plot copied to {img}")
    return result["per_beta"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="2 seeds, for a smoke run")
    p.add_argument("--skip", nargs="*", default=[], choices=["time", "baselines", "sweep"])
    p.add_argument("--json", metavar="PATH")
    a = p.parse_args()
    seeds = 2 if a.quick else a.seeds
    console.print(f"date {time.strftime('%Y-%m-%d %H:%M')}; python {sys.version.split()[0]}")
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        if "time" not in a.skip:
            result["time"] = part1(seeds, scratch)
        if "baselines" not in a.skip:
            result["baselines"] = part2(seeds)
        if "sweep" not in a.skip:
            result["sweep"] = part3(seeds, scratch)
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2, default=float))


if __name__ == "__main__":
    main()
