"""``rlf rlhf`` (the RLHF miniature end to end) and ``rlf rlhf sweep`` (the beta sweep)."""

from __future__ import annotations

import json
import sys

import tyro

from rlfoundations.rlhf.settings import RLHFSettings, SweepSettings
from rlfoundations.runs import clean_json

HEADLINE = ("seed", "beta", "baseline", "update", "steps")


def headline(summary: dict) -> dict:
    """The final JSON line: proxy and gold before and after, KL, r_phi's accuracy."""
    b, a = summary["before"], summary["after"]
    return {**{k: summary[k] for k in HEADLINE},
            "proxy_before": b["proxy"], "proxy_after": a["proxy"],
            "gold_before": b["gold"], "gold_after": a["gold"], "kl_after": a["kl"],
            "length_before": b["length"], "length_after": a["length"],
            "rm_heldout_accuracy": summary["rm_heldout_accuracy"],
            "rm_gold_ceiling": summary["rm_gold_ceiling"],
            "total_wall_s": summary["total_wall_s"], "run_dir": summary.get("run_dir")}


def main(argv: list[str], prog: str) -> int:
    from rlfoundations.rlhf.run import run

    s = tyro.cli(RLHFSettings, args=argv, prog=prog,
                 description=(RLHFSettings.__doc__ or "").strip())
    s.validate()
    summary = run(s)
    if "run_dir" in summary:
        d = summary["run_dir"]
        print(f"run written to {d}/: training.png (proxy, gold, KL against the update), "
              "samples_before.txt, samples_after.txt, progress.csv, summary.json, config.json, "
              "models.safetensors", file=sys.stderr)
    print(json.dumps(clean_json(headline(summary))))
    return 0


def sweep_main(argv: list[str], prog: str) -> int:
    from rich.console import Console
    from rich.table import Table

    from rlfoundations.rlhf.sweep import sweep

    s = tyro.cli(SweepSettings, args=argv, prog=prog,
                 description=(SweepSettings.__doc__ or "").strip())
    s.validate()
    console = Console(stderr=True)
    total = s.seeds * len(s.betas)
    done = []

    def on_run(summary):
        done.append(summary)
        console.print(f"[{len(done)}/{total}] seed {summary['seed']} beta {summary['beta']:g}: "
                      f"proxy {summary['after']['proxy']:+.2f} gold "
                      f"{summary['after']['gold']:+.2f} KL {summary['after']['kl']:.2f}")

    result = sweep(s, on_run)
    table = Table(title=f"beta sweep: {s.seeds} seeds, {s.base.steps} updates, "
                  f"baseline {s.base.baseline}; mean \\[95% CI] over seeds")
    for col in ("beta", "final proxy", "final gold", "gold gain over pi_ref", "peak gold",
                "final KL", "length"):
        table.add_column(col, justify="right")
    for beta, r in result["per_beta"].items():
        table.add_row(beta, *(_ci(r[k]) for k in ("proxy", "gold", "gold_gain", "peak_gold",
                                                  "kl", "length")))
    Console().print(table)
    console.print(f"plot: {result['plot']}; numbers: {s.out}/sweep.json")
    return 0


def _ci(d: dict) -> str:
    return f"{d['mean']:.2f} [{d['ci_low']:.2f}, {d['ci_high']:.2f}]"


__all__ = ["main", "sweep_main"]
