"""REINFORCE (Williams 1992), as the lesson defines it (71.5), with optional baselines.

1. Collect trajectories tau = (s_0, a_0, r_0, s_1, ...) with pi_theta.
2. Returns G_t = sum_{k=0}^{T-1-t} gamma^k r_{t+k} within each episode of T steps.
3. theta <- theta + alpha sum_t grad log pi_theta(a_t|s_t) G_t, i.e. minimise
   L(theta) = - sum_t log pi_theta(a_t|s_t) G_t with Adam.

Lesson defaults: one episode per update, gamma 0.99, lr 1e-3, returns normalized as
(G - mean) / (std + 1e-8). With K episodes per update, ``loss_reduction="sum"`` sums over
time and averages over the K episodes (K = 1: the lesson's loss exactly); "mean" averages
over all steps. Normalization then runs over all the batch's returns.

Baselines (they leave the gradient's expectation unchanged and lower its variance):
``mean`` subtracts the batch's mean return (a no-op when the returns are normalized, which
removes the mean already); ``value`` subtracts a learned V_phi(s_t), fitted to G_t by mean
squared error, with truncated episodes bootstrapping G from V of their final observation.
With a baseline, normalization applies to G_t - b.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from rlfoundations.advantages import discounted_cumsum, normalize
from rlfoundations.algos.common import adam, flat, grad_norm, make_value, values_of
from rlfoundations.nn import NumpyActor, policy_for
from rlfoundations.rollout import Batch, Collector, concat_envs
from rlfoundations.settings import TrainSettings, require


@dataclass
class ReinforceSettings(TrainSettings):
    """REINFORCE; defaults are the lesson's."""

    episodes: int = 1000
    """Training episodes (the budget; rounded up to a multiple of episodes_per_update)."""
    normalize_returns: bool = True
    """Normalize the returns of each update: (G - mean) / (std + 1e-8) (with a baseline,
    of G - b)."""
    episodes_per_update: int = 1
    """Episodes in each gradient step (a multiple of num_envs)."""
    loss_reduction: Literal["sum", "mean"] = "sum"
    """sum: sum over time, mean over episodes (the lesson's); mean: mean over all steps."""
    baseline: Literal["none", "mean", "value"] = "none"
    """Subtract nothing, the batch's mean return, or a learned V(s)."""
    vf_lr: float = 1e-3
    """Learning rate of the value baseline."""
    vf_hidden: tuple[int, ...] = (64, 64)
    """Hidden sizes of the value baseline."""
    max_grad_norm: float | None = None
    """Clip the policy gradient's global norm to this (None: no clipping, the lesson's)."""

    def validate(self) -> None:
        super().validate()
        require(self, ">= 1", "episodes")
        require(self, "> 0", "vf_lr", "max_grad_norm")
        if self.episodes_per_update < 1 or self.episodes_per_update % self.num_envs:
            raise ValueError(
                f"episodes_per_update ({self.episodes_per_update}) must be a positive "
                f"multiple of num_envs ({self.num_envs})")


class Reinforce:
    """Monte Carlo policy gradient. ``collect`` -> ``update``, driven by the trainer."""

    metrics = ("loss", "grad_norm", "entropy", "value_loss")

    def __init__(self, s: ReinforceSettings, observation_space, action_space,
                 rng: np.random.Generator):
        self.s = s
        self.policy = policy_for(s, observation_space, action_space)
        self.optimizer = adam(self.policy.parameters(), s.lr)
        self.value = None
        if s.baseline == "value":
            self.value = make_value(self.policy, observation_space.shape[0], s.vf_hidden,
                                    s.activation, shared_trunk=False)
            self.value_optimizer = adam(self.value.parameters(), s.vf_lr)
        self.actor = NumpyActor(self.policy, rng, action_space)
        self.params = list(self.policy.parameters())
        self.episodes_done = 0

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"policy": self.policy} | ({"value": self.value} if self.value else {})

    def finished(self, env_steps: int) -> bool:
        return self.episodes_done >= self.s.episodes

    def collect(self, collector: Collector) -> Batch:
        rounds = self.s.episodes_per_update // self.s.num_envs
        batches = [collector.episodes() for _ in range(rounds)]
        self.episodes_done += self.s.episodes_per_update
        return batches[0] if rounds == 1 else concat_envs(batches)

    def returns(self, batch: Batch) -> np.ndarray:
        """G_t for every step, (T, N): each column is one episode from t = 0 (then zeros)."""
        rewards = np.where(batch.valid, batch.rewards, 0.0)
        if self.value is not None:
            # A truncated episode's return includes gamma V(s_T) of its final observation
            # (not a terminated one, even when the time limit fell on the same step).
            last = batch.truncated & ~batch.terminated & batch.valid
            if last.any():
                v_next = values_of(self.value, batch.obs[1:])
                rewards = rewards + self.s.gamma * np.where(last, v_next, 0.0)
        return discounted_cumsum(rewards, self.s.gamma)

    def update(self, batch: Batch) -> dict[str, float]:
        s = self.s
        obs, actions, returns = flat(batch, self.returns(batch))
        weights = returns  # G_t, or G_t - b with a baseline
        value_loss = float("nan")
        if s.baseline == "mean":
            weights = returns - returns.mean()
        elif self.value is not None:
            values = self.value(obs)
            v_loss = (values - returns).pow(2).mean()
            self.value_optimizer.zero_grad(set_to_none=True)
            v_loss.backward()
            self.value_optimizer.step()
            value_loss = v_loss.item()
            weights = returns - values.detach()
        if s.normalize_returns:
            weights = normalize(weights)
        log_prob, entropy = self.policy.log_prob_entropy(obs, actions)
        if s.loss_reduction == "sum":
            loss = -(log_prob * weights).sum() / s.episodes_per_update
        else:
            loss = -(log_prob * weights).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = grad_norm(self.params, s.max_grad_norm)
        self.optimizer.step()
        return {"loss": loss.item(), "grad_norm": norm, "entropy": entropy.detach().mean().item(),
                "value_loss": value_loss}
