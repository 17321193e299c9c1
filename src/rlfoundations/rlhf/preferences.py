"""The humans: a hidden gold score, Bradley-Terry labels drawn from it, and the BT loss.

The gold score of a completion y with n content tokens (the learner never sees it while
training; it is only measured):

    gold(y) = #{distinct good tokens in y} - #{bad tokens in y} - LENGTH_COST max(0, n - LENGTH_OK)

People like a completion that mentions many different good words, dislike bad words, and
dislike rambling. Saying a good word twice earns nothing more, which pi_ref's pairs rarely
show (it seldom repeats a word), so a reward model may learn "count the good words"
instead: the proxy and the gold agree near pi_ref and part ways off it.

Labels (Bradley-Terry, Christiano et al. 2017; InstructGPT): for a pair (y_a, y_b) of one
prompt, y_a is preferred with probability

    P(y_a > y_b) = sigma((gold(y_a) - gold(y_b)) / label_noise)

(label_noise = 0: always the higher gold score; a tie by a fair coin). The reward model is
fit by the loss  L(phi) = - mean log sigma(r_phi(y_w) - r_phi(y_l)).
"""

from __future__ import annotations

import numpy as np
import torch

from rlfoundations.rlhf.language import Language, lengths, truncated

LENGTH_OK = 12
LENGTH_COST = 0.5


def gold_score(lang: Language, completions: np.ndarray) -> np.ndarray:
    """gold(y) for completions (N, T), (N,) float."""
    n_tok = lengths(completions, lang.eos)
    n = n_tok - (~truncated(completions, lang.eos))  # content tokens
    content = completions - lang.first_content
    counted = np.arange(completions.shape[1])[None] < n[:, None]
    seen = np.zeros((len(completions), lang.vocab), dtype=bool)
    rows = np.broadcast_to(np.arange(len(completions))[:, None], content.shape)
    seen[rows[counted], content[counted]] = True
    good = seen[:, lang.good].sum(1)
    bad = (np.isin(content, lang.bad) & counted).sum(1)
    return good - bad - LENGTH_COST * np.maximum(0, n - LENGTH_OK)


def bradley_terry_labels(gold_a: np.ndarray, gold_b: np.ndarray, label_noise: float,
                         rng: np.random.Generator) -> np.ndarray:
    """True where y_a is preferred: drawn with P = sigma((gold_a - gold_b) / label_noise)."""
    diff = np.asarray(gold_a, dtype=np.float64) - np.asarray(gold_b, dtype=np.float64)
    if label_noise == 0:
        p = np.where(diff > 0, 1.0, np.where(diff < 0, 0.0, 0.5))
    else:
        p = 1.0 / (1.0 + np.exp(-diff / label_noise))
    return rng.random(diff.shape) < p


def bradley_terry_loss(r_w: torch.Tensor, r_l: torch.Tensor) -> torch.Tensor:
    """- mean log sigma(r_phi(y_w) - r_phi(y_l)), computed as mean softplus(r_l - r_w)."""
    return torch.nn.functional.softplus(r_l - r_w).mean()


def pair_accuracy(score_a: np.ndarray, score_b: np.ndarray, a_preferred: np.ndarray) -> float:
    """Fraction of pairs whose label the scores order the same way (a tie counts 1/2)."""
    d = np.asarray(score_a, dtype=np.float64) - np.asarray(score_b, dtype=np.float64)
    agree = np.where(d == 0, 0.5, (d > 0) == a_preferred)
    return float(np.mean(agree))
