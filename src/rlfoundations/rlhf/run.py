"""``rlf rlhf``: the four stages end to end, and the run directory.

    1. pi_ref      sample a corpus from the language, fit the TinyLM by maximum likelihood
    2. humans      pairs of pi_ref's completions, labelled by Bradley-Terry on the gold score
    3. r_phi       the same network with a scalar head, fit by - log sigma(r_w - r_l)
    4. pi_theta    from pi_ref, REINFORCE on r_phi - beta KL (``finetune.Finetuner``)

    runs/rlhf-s<seed>-<time>/
      config.json         every setting, the language's good and bad tokens, versions
      progress.csv        rows by ``kind``: pretrain (epoch, nll), reward_model (epoch,
                          loss), update (step, proxy, gold, kl, kl_k1, kl_k3, return, ...)
      summary.json        the result (also printed as one JSON line)
      models.safetensors  policy.*, ref.*, reward_model.* (loading never unpickles)
      training.png        proxy, gold and KL against the update
      samples_before.txt  completions of pi_ref, samples_after.txt of pi_theta, with scores
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from rlfoundations._version import __version__
from rlfoundations.rlhf.finetune import Finetuner
from rlfoundations.rlhf.language import Language, lengths, make_language
from rlfoundations.rlhf.model import RewardModel, TinyLM, n_params
from rlfoundations.rlhf.preferences import gold_score
from rlfoundations.rlhf.pretrain import pretrain
from rlfoundations.rlhf.reward_model import sample_pairs, score, train_reward_model
from rlfoundations.rlhf.settings import RLHFSettings
from rlfoundations.runs import ProgressLog, atomic_write, fresh_dir, save_modules, write_json

COLUMNS = ["kind", "epoch", "nll", "loss", "step", "wall_s", "proxy", "gold", "kl", "kl_k1",
           "kl_k3", "kl_in_reward", "return", "length", "entropy", "grad_norm"]
SHOWN_SAMPLES = 24


@dataclass
class Prepared:
    """Stages 1-3, shareable by several fine-tunings (the beta sweep)."""

    lang: Language
    ref: TinyLM
    rm: RewardModel
    metrics: dict
    rows: list[dict]


def prepare(s: RLHFSettings, progress=None) -> Prepared:
    """The language, pi_ref, the labelled pairs and r_phi, all from ``s.seed``."""
    torch.set_num_threads(s.torch_threads)  # torch's default, all cores, is slower at this size
    torch.manual_seed(s.seed)
    rng = np.random.default_rng(s.seed)
    gen = torch.Generator().manual_seed(s.seed)
    lang = make_language(s.vocab, s.n_prompts, s.mean_len, s.max_len, s.language_seed)
    rows: list[dict] = []
    t0 = time.perf_counter()

    def pre_epoch(epoch, nll):
        rows.append({"kind": "pretrain", "epoch": epoch, "nll": nll})
        _advance(progress, "pretrain pi_ref")

    ref, lm_metrics = pretrain(lang, s.corpus_size, s.pretrain_epochs, s.pretrain_lr,
                               s.batch_size, s.embed, s.hidden, rng, pre_epoch)
    t1 = time.perf_counter()
    train = sample_pairs(ref, lang, s.pairs, s.label_noise, rng, gen)
    heldout = sample_pairs(ref, lang, s.heldout_pairs, s.label_noise, rng, gen)

    def rm_epoch(epoch, loss):
        rows.append({"kind": "reward_model", "epoch": epoch, "loss": loss})
        _advance(progress, "reward model")

    rm, rm_metrics = train_reward_model(ref, lang, train, heldout, s.rm_epochs, s.rm_lr,
                                        s.batch_size, gen, rm_epoch)
    t2 = time.perf_counter()
    metrics = {"pi_ref": lm_metrics | {"params": n_params(ref), "wall_s": t1 - t0},
               "reward_model": rm_metrics | {"params": n_params(rm), "wall_s": t2 - t1}}
    return Prepared(lang, ref, rm, metrics, rows)


def run(s: RLHFSettings, prepared: Prepared | None = None) -> dict:
    """Stages 1-4 (1-3 taken from ``prepared`` if given); the summary dict."""
    return execute(s, prepared)[0]


def execute(s: RLHFSettings, prepared: Prepared | None = None) -> tuple[dict, list[dict]]:
    """``run``, also returning the fine-tuning's per-update rows (as in progress.csv)."""
    s.validate()
    torch.set_num_threads(s.torch_threads)
    t_start = time.perf_counter()
    progress = _Progress(s)
    try:
        if prepared is None:
            prepared = prepare(s, progress)
        lang, ref = prepared.lang, prepared.ref
        run_dir = _run_dir(s) if s.save else None
        if run_dir is not None:
            write_json(run_dir / "config.json", asdict(s) | {
                "good_tokens": lang.good.tolist(), "bad_tokens": lang.bad.tolist(),
                "versions": {"rlfoundations": __version__, "torch": torch.__version__,
                             "numpy": np.__version__, "python": sys.version.split()[0]}})
        log = ProgressLog(run_dir / "progress.csv" if run_dir else None, COLUMNS)
        for row in prepared.rows:
            log.add(**row)
        # stage 4, with a stream of its own so it does not depend on how 1-3 were made
        torch.manual_seed(s.seed + 1)
        policy = TinyLM(lang.size, s.embed, s.hidden)
        policy.load_state_dict(ref.state_dict())
        tuner = Finetuner(policy, ref, prepared.rm, lang, s, np.random.default_rng(s.seed + 1),
                          torch.Generator().manual_seed(s.seed + 1))
        before = tuner.evaluate(s.eval_samples, seed=s.seed + 1000)
        variance = {}
        if s.probe_sequences:
            variance["at_ref"] = tuner.gradient_variance(s.probe_sequences, s.seed + 2000)
        samples_before = _samples(tuner, s, "pi_ref")
        t_rl = time.perf_counter()
        for step in range(1, s.steps + 1):
            m = tuner.step()
            log.add(kind="update", step=step, wall_s=time.perf_counter() - t_rl, **m)
            progress.update(m)
        rl_wall = time.perf_counter() - t_rl
        after = tuner.evaluate(s.eval_samples, seed=s.seed + 1000)
        if s.probe_sequences:
            variance["at_final"] = tuner.gradient_variance(s.probe_sequences, s.seed + 2000)
        samples_after = _samples(tuner, s, "pi_theta")
    finally:
        progress.close()
    updates = [r for r in log.rows if r["kind"] == "update"]
    rm = prepared.metrics["reward_model"]
    summary = {"seed": s.seed, "beta": s.beta, "baseline": s.baseline, "update": s.update,
               "kl_estimator": s.kl_estimator, "steps": s.steps,
               "before": before, "after": after,
               "gold_gain": after["gold"] - before["gold"],
               "proxy_gain": after["proxy"] - before["proxy"],
               "rm_heldout_accuracy": rm["heldout_accuracy"],
               "rm_gold_ceiling": rm["heldout_gold_ceiling"],
               "peak_gold_during_training": float(max(r["gold"] for r in updates)),
               **prepared.metrics, "gradient_variance": variance,
               "finetune_wall_s": rl_wall, "total_wall_s": time.perf_counter() - t_start}
    if run_dir is not None:
        from rlfoundations.rlhf.plots import training_curves

        log.flush()
        save_modules(run_dir / "models.safetensors",
                     {"policy": policy, "ref": ref, "reward_model": prepared.rm})
        atomic_write(run_dir / "samples_before.txt", samples_before)
        atomic_write(run_dir / "samples_after.txt", samples_after)
        training_curves(updates, before, run_dir / "training.png",
                        title=f"RLHF miniature: beta {s.beta:g}, baseline {s.baseline}, "
                              f"seed {s.seed}")
        summary["run_dir"] = str(run_dir)
        write_json(run_dir / "summary.json", summary)
    return summary, updates


def _samples(tuner: Finetuner, s: RLHFSettings, who: str) -> str:
    """SHOWN_SAMPLES completions (temperature s.temperature) with their gold and proxy."""
    lang = tuner.lang
    rng = np.random.default_rng(s.seed + 7)
    prompts = rng.integers(0, lang.n_prompts, SHOWN_SAMPLES)
    gen = torch.Generator().manual_seed(s.seed + 7)
    ys = tuner.policy.sample(torch.as_tensor(prompts), lang.max_len, lang.eos, s.temperature,
                             gen).numpy()
    gold, proxy = gold_score(lang, ys), score(tuner.rm, lang, prompts, ys)
    lines = [f"# {who}, temperature {s.temperature:g}; '+' good token, '-' bad token",
             f"# good: {lang.good.tolist()}, bad: {lang.bad.tolist()} (content ids)",
             "# gold   proxy  completion"]
    for p, y, g, r in zip(prompts, ys, gold, proxy, strict=True):
        lines.append(f"{g:6.2f} {r:6.2f}  {lang.decode(int(p), y)}")
    lines.append(f"# mean gold {gold.mean():.3f}, mean proxy {proxy.mean():.3f}, mean length "
                 f"{lengths(ys, lang.eos).mean():.2f}")
    return "\n".join(lines) + "\n"


def _run_dir(s: RLHFSettings) -> Path:
    return Path(s.run_dir) if s.run_dir else fresh_dir(s.runs_root, f"rlhf-s{s.seed}")


class _Progress:
    """One rich bar per stage on stderr (nothing when quiet)."""

    def __init__(self, s: RLHFSettings):
        self.bar, self.tasks = None, {}
        if s.quiet:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self.bar = Progress(TextColumn("{task.description:<16}"), BarColumn(bar_width=20),
                            MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                            console=Console(stderr=True))
        for name, total in (("pretrain pi_ref", s.pretrain_epochs),
                            ("reward model", s.rm_epochs), ("fine-tune", s.steps)):
            self.tasks[name] = self.bar.add_task(name, total=total, info="")
        self.bar.start()

    def advance(self, name: str, info: str = "") -> None:
        if self.bar is not None:
            self.bar.update(self.tasks[name], advance=1, info=info)

    def update(self, m: dict) -> None:
        self.advance("fine-tune", f"proxy {m['proxy']:+.2f} gold {m['gold']:+.2f} "
                                  f"KL {m['kl']:.2f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _advance(progress: _Progress | None, name: str) -> None:
    if progress is not None:
        progress.advance(name)
