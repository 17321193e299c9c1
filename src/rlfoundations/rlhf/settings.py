"""Settings of the RLHF miniature (``rlf rlhf``), free of torch so ``--help`` stays fast.

One dataclass drives the four stages, in order: the language and pi_ref's pretraining,
the gold labeller's Bradley-Terry pairs, the reward model r_phi, and RL fine-tuning of
pi_theta on the token MDP. TRL's names for the same knobs, where it has them: ``beta``
(``kl_coef``), ``k`` (``rloo_k`` / ``num_generations``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

from annotated_types import Ge

from rlfoundations.settings import (
    Count,
    NonNegative,
    NonNegativeInt,
    Positive,
    Seed,
    Unit,
    check,
)


@dataclass
class RLHFSettings:
    """RLHF in miniature: pretrain pi_ref, label pairs with a hidden gold score, fit a reward
    model, then fine-tune with REINFORCE (or a PPO-clip update) against r_phi - beta KL."""

    seed: Seed = 0
    """Seed of everything: the corpus, pi_ref, the labels, r_phi and the fine-tuning."""
    # -- the language
    vocab: Count = 24
    """Content tokens of the language (plus one EOS token and n_prompts prompt tokens)."""
    n_prompts: Count = 4
    """Prompt tokens; a prompt picks the distribution of the first content token."""
    mean_len: Positive = 8.0
    """Length (content tokens) at which the grammar's stop probability reaches 1/2."""
    max_len: Annotated[int, Ge(2)] = 24
    """Most tokens in a completion; one that reaches it without EOS is truncated there."""
    language_seed: Seed = 1234
    """Seed of the grammar itself (its transitions and which tokens are good or bad), kept
    apart from seed so that all seeds learn the same language and the same gold score."""
    # -- pi_ref
    corpus_size: Count = 4000
    """Sequences in the pretraining corpus."""
    embed: Count = 32
    """Token embedding size of the GRU language model (and of r_phi)."""
    hidden: Count = 64
    """GRU hidden size."""
    pretrain_epochs: Count = 6
    """Passes of maximum-likelihood pretraining over the corpus."""
    pretrain_lr: Positive = 3e-3
    """Adam learning rate of pretraining."""
    batch_size: Count = 128
    """Minibatch of pretraining and reward-model training."""
    # -- the humans
    pairs: Count = 2000
    """Preference pairs (two samples of pi_ref for one prompt) to train r_phi on."""
    heldout_pairs: Count = 1000
    """Held-out pairs to measure r_phi's accuracy on."""
    label_noise: NonNegative = 0.5
    """Bradley-Terry temperature of the labeller: P(y_a preferred) = sigma((g_a - g_b) /
    label_noise), g the gold score (0: always the higher gold score, ties by coin)."""
    # -- r_phi
    rm_epochs: Count = 8
    """Passes of Bradley-Terry training over the pairs."""
    rm_lr: Positive = 2e-3
    """Adam learning rate of the reward model."""
    # -- RL fine-tuning
    steps: Count = 150
    """Policy updates."""
    prompts_per_step: Count = 16
    """Prompts per update."""
    k: Count = 4
    """Completions sampled per prompt (TRL: rloo_k, num_generations)."""
    beta: NonNegative = 0.05
    """KL coefficient: per-token reward -beta k(a_t, s_t) (TRL: beta, kl_coef)."""
    kl_estimator: Literal["k1", "k3"] = "k1"
    """Per-token KL estimator in the reward: k1 = log pi_theta/pi_ref (unbiased gradient
    with REINFORCE), k3 = (rho - 1) - log rho, rho = pi_ref/pi_theta (lower variance, >= 0,
    but its score-function gradient is biased)."""
    baseline: Literal["none", "mean", "rloo"] = "rloo"
    """b subtracted from G_t: nothing, the batch's mean return, or the mean return of the
    other k - 1 completions of the same prompt (RLOO, leave-one-out)."""
    update: Literal["reinforce", "ppo"] = "reinforce"
    """reinforce: one gradient step per batch, the lesson's loss; ppo: ppo_epochs steps on
    the clipped surrogate (rlfoundations.losses.clipped_surrogate), same advantages."""
    ppo_epochs: Count = 4
    """ppo: gradient steps per batch."""
    clip_range: Positive = 0.2
    """ppo: eps of the clipped ratio."""
    lr: Positive = 3e-4
    """Adam learning rate of pi_theta."""
    gamma: Unit = 1.0
    """Discount of the token MDP (1: the return is the whole completion's reward)."""
    max_grad_norm: Positive | None = 1.0
    """Clip the policy gradient's global norm (None: no clipping)."""
    # -- measurement and files
    eval_samples: Count = 512
    """Completions of pi_ref and of the final pi_theta scored before and after."""
    probe_sequences: NonNegativeInt = 128
    """Sequences (prompts x k) at which the gradient variance of each baseline is measured,
    at pi_ref and at the final pi_theta (0: skip)."""
    temperature: Positive = 1.0
    """Sampling temperature of the samples written before and after (training samples at 1:
    the KL is that of the policy itself)."""
    run_dir: str | None = None
    """Write the run here (default: runs_root/rlhf-s<seed>-<time>)."""
    runs_root: str = "runs"
    """Parent folder of the default run directory."""
    save: bool = True
    """Write the run directory (config, progress, summary, models, plots, samples)."""
    quiet: bool = False
    """No progress bar."""
    torch_threads: Count = 1
    """torch intra-op threads (one is fastest for these tiny models here)."""

    def validate(self) -> None:
        """Check every setting (ranges: the field types, rlfoundations.settings.check)."""
        check(self, "rlhf settings")

    def cross_check(self) -> None:
        if self.vocab < 8:
            raise ValueError(f"vocab must be >= 8 (4 good and 4 bad tokens), got {self.vocab}")
        if self.baseline == "rloo" and self.k < 2:
            raise ValueError(f"k must be >= 2 for baseline 'rloo' (leave-one-out), got {self.k}")


@dataclass
class SweepSettings:
    """The beta sweep: for each seed, one pi_ref and one r_phi, then one fine-tuning per beta;
    proxy and gold against KL, to look for reward-model over-optimization (Gao et al. 2022)."""

    betas: tuple[float, ...] = (0.0, 0.01, 0.03, 0.1, 0.3)
    """KL coefficients to fine-tune with (include 0: no penalty at all)."""
    seeds: Count = 5
    """Seeds 0 .. seeds-1."""
    out: str = "runs/rlhf-sweep"
    """Folder of the sweep: sweep.json, sweep.png and one run folder per (seed, beta)."""
    base: RLHFSettings = field(default_factory=lambda: RLHFSettings(
        steps=300, probe_sequences=0, quiet=True))
    """Settings shared by every run (beta, seed and run_dir are set by the sweep); by
    default twice ``rlf rlhf``'s steps, to see where each beta goes, and no variance probe."""

    def validate(self) -> None:
        check(self, "rlhf sweep settings")

    def cross_check(self) -> None:
        if not self.betas or any(b < 0 for b in self.betas):
            raise ValueError(f"betas must be one or more values >= 0, got {list(self.betas)}")
        self.base.validate()
