"""The tiny causal language model pi(y_t | x, y_<t) and the reward model r_phi(x, y).

One architecture for both (as in InstructGPT, where r_phi starts from the SFT model):
token embedding -> one GRU layer -> a linear head, with ``out`` = the vocabulary size
(logits of the next token) or 1 (a scalar score, read at the completion's last token).
About 20k parameters at the defaults.

Shapes: prompts (N,), completions (N, T) (T = max_len, EOS-padded), a mask ``valid``
(N, T) of the tokens that count (see ``rlfoundations.rlhf.language.lengths``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class TinyLM(nn.Module):
    """Embedding, GRU, linear head; ``forward(tokens)`` gives (N, L, out)."""

    def __init__(self, vocab_size: int, embed: int = 32, hidden: int = 64, out: int | None = None):
        super().__init__()
        self.vocab_size = vocab_size
        self.embed = nn.Embedding(vocab_size, embed)
        self.gru = nn.GRU(embed, hidden, batch_first=True)
        self.head = nn.Linear(hidden, vocab_size if out is None else out)

    def forward(self, tokens: torch.Tensor, h: torch.Tensor | None = None):
        features, h = self.gru(self.embed(tokens), h)
        return self.head(features), h

    def logits(self, prompts: torch.Tensor, completions: torch.Tensor) -> torch.Tensor:
        """Logits of each completion token given its prefix s_t = (x, y_<t): (N, T, V)."""
        inputs = torch.cat([prompts[:, None], completions[:, :-1]], 1)
        return self(inputs)[0]

    def log_probs(self, prompts: torch.Tensor, completions: torch.Tensor,
                  valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """log pi(a_t | s_t) of the taken tokens (N, T) (0 where not valid), and the whole
        log-distributions log pi(. | s_t) (N, T, V)."""
        logp_all = torch.log_softmax(self.logits(prompts, completions), -1)
        logp = logp_all.gather(-1, completions[..., None]).squeeze(-1)
        return logp * valid, logp_all

    @torch.no_grad()
    def sample(self, prompts: torch.Tensor, max_len: int, eos: int, temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Completions a_t ~ softmax(logits(s_t) / temperature), (N, max_len), EOS-padded."""
        n = len(prompts)
        out = torch.full((n, max_len), eos, dtype=torch.long)
        alive = torch.ones(n, dtype=torch.bool)
        tok, h = prompts[:, None], None
        for t in range(max_len):
            logits, h = self(tok, h)
            probs = torch.softmax(logits[:, -1] / temperature, -1)
            nxt = torch.multinomial(probs, 1, generator=generator).squeeze(1)
            out[:, t] = torch.where(alive, nxt, eos)
            alive &= nxt != eos
            if not alive.any():
                break
            tok = nxt[:, None]
        return out


class RewardModel(nn.Module):
    """r_phi(x, y): the TinyLM trunk with a scalar head read at the last token that counts
    (EOS, or the last token of a truncated completion)."""

    shift: torch.Tensor  # buffers (registered below), declared for the type checker
    scale: torch.Tensor

    def __init__(self, vocab_size: int, embed: int = 32, hidden: int = 64):
        super().__init__()
        self.lm = TinyLM(vocab_size, embed, hidden, out=1)
        # r_phi is used as a reward scaled to pi_ref's samples (mean 0, std 1): set by
        # ``calibrate``; buffers, so they are saved with the parameters.
        self.register_buffer("shift", torch.zeros(()))
        self.register_buffer("scale", torch.ones(()))

    @classmethod
    def from_lm(cls, lm: TinyLM) -> RewardModel:
        """Start from a pretrained language model's embedding and GRU (a fresh head)."""
        rm = cls(lm.vocab_size, lm.embed.embedding_dim, lm.gru.hidden_size)
        rm.lm.embed.load_state_dict(lm.embed.state_dict())
        rm.lm.gru.load_state_dict(lm.gru.state_dict())
        return rm

    def raw(self, prompts: torch.Tensor, completions: torch.Tensor,
            lengths: torch.Tensor) -> torch.Tensor:
        """The score before calibration, (N,): the head at position lengths (the token
        x, y_0 .. y_{n-1} has index n in the input)."""
        inputs = torch.cat([prompts[:, None], completions], 1)
        scores = self.lm(inputs)[0].squeeze(-1)
        return scores.gather(1, lengths[:, None]).squeeze(1)

    def forward(self, prompts, completions, lengths) -> torch.Tensor:
        return (self.raw(prompts, completions, lengths) - self.shift) / self.scale

    @torch.no_grad()
    def calibrate(self, prompts, completions, lengths) -> None:
        """Shift and scale so that these (pi_ref's) completions score mean 0, std 1."""
        r = self.raw(prompts, completions, lengths)
        self.shift.fill_(r.mean())
        self.scale.fill_(r.std().clamp_min(1e-6))


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def as_tensors(prompts: np.ndarray, completions: np.ndarray, lengths: np.ndarray):
    """numpy -> torch (long), plus the mask valid (N, T) of the tokens that count."""
    p, c, n = (torch.as_tensor(a, dtype=torch.long) for a in (prompts, completions, lengths))
    valid = torch.arange(c.shape[1])[None] < n[:, None]
    return p, c, n, valid
