"""pi_ref: the tiny language model fit to the corpus by maximum likelihood.

    L(theta) = - (1 / #tokens) sum_{sequences} sum_t log pi_theta(y_t | x, y_<t)

over the tokens that count (the completion and its EOS). The grammar's own per-token
entropy, - mean log p(y | x) / #tokens on the same held-out sequences, is the floor of this
loss: ``heldout_nll - grammar_nll`` is how far pi_ref is from the language itself.
"""

from __future__ import annotations

import numpy as np
import torch

from rlfoundations.rlhf.language import Language, lengths
from rlfoundations.rlhf.model import TinyLM, as_tensors


def nll(lm: TinyLM, prompts, completions, n) -> float:
    """Mean negative log-likelihood per token that counts (nats)."""
    p, c, n, valid = as_tensors(prompts, completions, n)
    with torch.no_grad():
        logp, _ = lm.log_probs(p, c, valid)
    return float(-logp.sum() / valid.sum())


def pretrain(lang: Language, corpus_size: int, epochs: int, lr: float, batch_size: int,
             embed: int, hidden: int, rng: np.random.Generator,
             on_epoch=None) -> tuple[TinyLM, dict]:
    """Sample a corpus (plus 10% held out), fit a TinyLM; returns it and its metrics
    (per-token NLL: train, held-out, and the grammar's own on the held-out sequences)."""
    prompts, completions = lang.corpus(corpus_size, rng)
    hp, hc = lang.corpus(max(corpus_size // 10, 1), rng)
    n, hn = lengths(completions, lang.eos), lengths(hc, lang.eos)
    lm = TinyLM(lang.size, embed, hidden)
    opt = torch.optim.Adam(lm.parameters(), lr=lr)
    p, c, nt, valid = as_tensors(prompts, completions, n)
    gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
    for epoch in range(epochs):
        perm = torch.randperm(len(p), generator=gen)
        total, count = 0.0, 0
        for start in range(0, len(p), batch_size):
            idx = perm[start:start + batch_size]
            logp, _ = lm.log_probs(p[idx], c[idx], valid[idx])
            loss = -logp.sum() / valid[idx].sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
            count += len(idx)
        if on_epoch is not None:
            on_epoch(epoch + 1, total / count)
    grammar = float(-lang.log_prob(hp, hc).sum() / hn.sum())
    return lm, {"train_nll": total / count, "heldout_nll": nll(lm, hp, hc, hn),
                "grammar_nll": grammar}
