"""r_phi: pairs of pi_ref's completions, labelled by the gold labeller, fit by Bradley-Terry.

Each pair is two completions of one prompt, sampled from pi_ref at temperature 1 (as
InstructGPT's labellers compare samples of the SFT model). r_phi starts from pi_ref's trunk
and minimises - mean log sigma(r_phi(y_w) - r_phi(y_l)). Reported on held-out pairs:

    accuracy          how often r_phi orders a pair as its (noisy) label does
    gold_ceiling      how often the gold score itself does: the best any model can do
                      against these labels (< 1 because the labels are noisy)
    gold_order        how often r_phi orders a pair as the gold score does (ties excluded)

Afterwards r_phi is calibrated: shifted and scaled so pi_ref's completions score mean 0 and
std 1, which makes beta comparable across seeds.
"""

from __future__ import annotations

import numpy as np
import torch

from rlfoundations.rlhf.language import Language, lengths
from rlfoundations.rlhf.model import RewardModel, TinyLM
from rlfoundations.rlhf.preferences import (
    bradley_terry_labels,
    bradley_terry_loss,
    gold_score,
    pair_accuracy,
)


def sample_pairs(lm: TinyLM, lang: Language, n_pairs: int, label_noise: float,
                 rng: np.random.Generator, gen: torch.Generator) -> dict[str, np.ndarray]:
    """n_pairs prompts, two pi_ref completions each, their gold scores and the labels."""
    prompts = rng.integers(0, lang.n_prompts, n_pairs)
    p = torch.as_tensor(np.concatenate([prompts, prompts]))
    ys = lm.sample(p, lang.max_len, lang.eos, generator=gen).numpy()
    ya, yb = ys[:n_pairs], ys[n_pairs:]
    ga, gb = gold_score(lang, ya), gold_score(lang, yb)
    return {"prompts": prompts, "a": ya, "b": yb, "gold_a": ga, "gold_b": gb,
            "a_preferred": bradley_terry_labels(ga, gb, label_noise, rng)}


def score(rm: RewardModel, lang: Language, prompts: np.ndarray, ys: np.ndarray,
          raw: bool = False) -> np.ndarray:
    with torch.no_grad():
        p, y = torch.as_tensor(prompts), torch.as_tensor(ys)
        n = torch.as_tensor(lengths(ys, lang.eos))
        return (rm.raw(p, y, n) if raw else rm(p, y, n)).numpy()


def evaluate(rm: RewardModel, lang: Language, pairs: dict) -> dict[str, float]:
    ra = score(rm, lang, pairs["prompts"], pairs["a"], raw=True)
    rb = score(rm, lang, pairs["prompts"], pairs["b"], raw=True)
    lab = pairs["a_preferred"]
    untied = pairs["gold_a"] != pairs["gold_b"]
    gold_order = pair_accuracy(ra[untied], rb[untied], (pairs["gold_a"] > pairs["gold_b"])[untied])
    return {"accuracy": pair_accuracy(ra, rb, lab),
            "gold_ceiling": pair_accuracy(pairs["gold_a"], pairs["gold_b"], lab),
            "gold_order": gold_order}


def train_reward_model(lm: TinyLM, lang: Language, train: dict, heldout: dict, epochs: int,
                       lr: float, batch_size: int, gen: torch.Generator,
                       on_epoch=None) -> tuple[RewardModel, dict]:
    """Fit r_phi on ``train`` pairs by Bradley-Terry; metrics on ``heldout`` (module doc)."""
    rm = RewardModel.from_lm(lm)
    opt = torch.optim.Adam(rm.parameters(), lr=lr)
    lab = torch.as_tensor(train["a_preferred"])
    p = torch.as_tensor(train["prompts"])
    ya, yb = torch.as_tensor(train["a"]), torch.as_tensor(train["b"])
    w = torch.where(lab[:, None], ya, yb)  # the preferred completion y_w
    lo = torch.where(lab[:, None], yb, ya)  # y_l
    nw = torch.as_tensor(lengths(w.numpy(), lang.eos))
    nl = torch.as_tensor(lengths(lo.numpy(), lang.eos))
    loss_sum = 0.0
    for epoch in range(epochs):
        perm = torch.randperm(len(p), generator=gen)
        loss_sum, count = 0.0, 0
        for start in range(0, len(p), batch_size):
            i = perm[start:start + batch_size]
            pp = torch.cat([p[i], p[i]])
            r = rm.raw(pp, torch.cat([w[i], lo[i]]), torch.cat([nw[i], nl[i]]))
            loss = bradley_terry_loss(r[: len(i)], r[len(i):])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_sum += loss.item() * len(i)
            count += len(i)
        loss_sum /= count
        if on_epoch is not None:
            on_epoch(epoch + 1, loss_sum)
    metrics = {"train_loss": loss_sum, "train_accuracy": evaluate(rm, lang, train)["accuracy"]}
    metrics |= {f"heldout_{k}": v for k, v in evaluate(rm, lang, heldout).items()}
    # calibrate on pi_ref's completions (both halves of the held-out pairs)
    hp = torch.as_tensor(np.concatenate([heldout["prompts"]] * 2))
    hy = np.concatenate([heldout["a"], heldout["b"]])
    rm.calibrate(hp, torch.as_tensor(hy), torch.as_tensor(lengths(hy, lang.eos)))
    return rm, metrics
