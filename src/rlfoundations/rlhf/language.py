"""The synthetic language: a tiny grammar the package generates, so nothing is downloaded.

Token ids: 0 .. n_prompts-1 are prompts, n_prompts is EOS, then ``vocab`` content tokens.
A sequence is a prompt x followed by a completion y = (y_0, ..., y_{n-1}, EOS):

    y_0       ~ start[x]                          (each prompt favours a few first tokens)
    y_{t+1}   ~ P(. | y_t)                        (a sparse first-order Markov chain)
    stop after y_t with probability sigma((t + 1 - mean_len) / 1.5)

so the true log-likelihood log p(y | x) is known in closed form (``log_prob``), and the
language model's held-out loss can be compared with the grammar's own entropy. Completions
are stored as (N, max_len) int64 arrays padded with EOS after the first EOS; ``lengths`` are
the tokens that count (the EOS included, or max_len for a truncated completion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BRANCHING = 4  # successors per content token
STOP_WIDTH = 1.5


@dataclass
class Language:
    """The grammar: ``start`` (n_prompts, vocab) and ``transitions`` (vocab, vocab) over
    content tokens; ``good`` and ``bad``: content token indices (0-based) the gold labeller
    likes and dislikes (see ``rlfoundations.rlhf.preferences``)."""

    n_prompts: int
    vocab: int
    mean_len: float
    max_len: int
    start: np.ndarray
    transitions: np.ndarray
    good: np.ndarray
    bad: np.ndarray

    @property
    def eos(self) -> int:
        return self.n_prompts

    @property
    def first_content(self) -> int:
        return self.n_prompts + 1

    @property
    def size(self) -> int:
        """Vocabulary size of the model: prompts, EOS and content tokens."""
        return self.n_prompts + 1 + self.vocab

    def stop_prob(self, n: np.ndarray) -> np.ndarray:
        """P(EOS after n content tokens) = sigma((n - mean_len) / 1.5); 0 before the first."""
        n = np.asarray(n, dtype=np.float64)
        return np.where(n >= 1, 1.0 / (1.0 + np.exp(-(n - self.mean_len) / STOP_WIDTH)), 0.0)

    def sample(self, prompts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Completions (N, max_len) for ``prompts`` (N,), EOS-padded."""
        n = len(prompts)
        out = np.full((n, self.max_len), self.eos, dtype=np.int64)
        alive = np.ones(n, dtype=bool)
        cur = _draw(self.start[prompts], rng)
        for t in range(self.max_len):
            out[alive, t] = cur[alive] + self.first_content
            if t + 1 == self.max_len:
                break
            alive &= rng.random(n) >= self.stop_prob(np.full(n, t + 1))
            if not alive.any():
                break
            cur = _draw(self.transitions[cur], rng)
        return out

    def corpus(self, size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``size`` prompts (uniform) and their completions."""
        prompts = rng.integers(0, self.n_prompts, size)
        return prompts, self.sample(prompts, rng)

    def log_prob(self, prompts: np.ndarray, completions: np.ndarray) -> np.ndarray:
        """log p(y | x) under the grammar, (N,) (-inf for a completion it cannot produce)."""
        content = completions - self.first_content
        n = lengths(completions, self.eos) - (~truncated(completions, self.eos))
        with np.errstate(divide="ignore"):
            out = np.log(self.start[prompts, content[:, 0]])
            for t in range(1, self.max_len):
                on = t < n
                prev, cur = content[on, t - 1], content[on, t]
                out[on] += np.log(self.transitions[prev, cur]) + np.log1p(
                    -self.stop_prob(np.full(on.sum(), t)))
            ended = n < self.max_len
            out[ended] += np.log(self.stop_prob(n[ended]))
        return out

    def decode(self, prompt: int, completion: np.ndarray) -> str:
        """'p2 | c05 c11 c03 <eos>': prompt, content tokens (g/b marks good/bad), EOS."""
        words = []
        for tok in completion[: lengths(completion[None], self.eos)[0]]:
            if tok == self.eos:
                words.append("<eos>")
                continue
            c = int(tok) - self.first_content
            mark = "+" if c in self.good else "-" if c in self.bad else ""
            words.append(f"c{c:02d}{mark}")
        return f"p{prompt} | " + " ".join(words)


def make_language(vocab: int = 24, n_prompts: int = 4, mean_len: float = 8.0,
                  max_len: int = 24, seed: int = 1234) -> Language:
    """A random grammar: each content token has BRANCHING successors with Dirichlet(1)
    weights, each prompt 6 first tokens; 4 good and 4 bad tokens drawn apart."""
    rng = np.random.default_rng(seed)
    transitions = np.zeros((vocab, vocab))
    for i in range(vocab):
        succ = rng.choice(np.delete(np.arange(vocab), i), BRANCHING, replace=False)
        transitions[i, succ] = rng.dirichlet(np.ones(BRANCHING))
    start = np.zeros((n_prompts, vocab))
    for p in range(n_prompts):
        first = rng.choice(vocab, min(6, vocab), replace=False)
        start[p, first] = rng.dirichlet(np.ones(len(first)))
    marked = rng.choice(vocab, 8, replace=False)
    return Language(n_prompts, vocab, mean_len, max_len, start, transitions,
                    np.sort(marked[:4]), np.sort(marked[4:]))


def lengths(completions: np.ndarray, eos: int) -> np.ndarray:
    """Tokens that count per completion, (N,): up to and including the first EOS, or all
    max_len of a truncated one."""
    is_eos = completions == eos
    first = np.where(is_eos.any(1), is_eos.argmax(1) + 1, completions.shape[1])
    return first.astype(np.int64)


def truncated(completions: np.ndarray, eos: int) -> np.ndarray:
    """Whether a completion reached max_len without EOS, (N,)."""
    return ~(completions == eos).any(1)


def _draw(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One index per row of ``probs`` (N, K), by inverse CDF."""
    u = rng.random((len(probs), 1))
    return np.minimum((probs.cumsum(1) < u).sum(1), probs.shape[1] - 1)
