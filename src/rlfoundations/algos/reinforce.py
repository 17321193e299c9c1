"""REINFORCE (Williams 1992), as the lesson defines it (71.5), with optional baselines.

1. Collect trajectories tau = (s_0, a_0, r_0, s_1, ...) with pi_theta.
2. Returns G_t = sum_{k=0}^{T-1-t} gamma^k r_{t+k} within each episode of T steps.
3. theta <- theta + alpha sum_t grad log pi_theta(a_t|s_t) G_t, i.e. minimise
   L(theta) = - sum_t log pi_theta(a_t|s_t) G_t with Adam.

G_t is GAE with lambda = 1 and V = 0 (``OnPolicyAlgorithm.advantages``): one implementation
of the discounted return serves REINFORCE, A2C and PPO.

Lesson defaults: one episode per update, gamma 0.99, lr 1e-3, returns normalized as
(G - mean) / (std + 1e-8). With K episodes per update, ``loss_reduction="sum"`` sums over
time and averages over the K episodes (K = 1: the lesson's loss exactly); "mean" averages
over all steps. Normalization then runs over all the batch's returns.

Baselines (they leave the gradient's expectation unchanged and lower its variance):
``mean`` subtracts the batch's mean return (a no-op when the returns are normalized, which
removes the mean already); ``value`` subtracts a learned V_phi(s_t), fitted to G_t by mean
squared error in the same optimizer step, with truncated episodes bootstrapping G from V of
their final observation (GAE's delta does exactly that). With a baseline, normalization
applies to G_t - b.
"""

from __future__ import annotations

from typing import ClassVar

from rlfoundations.advantages import normalize
from rlfoundations.algos.base import OnPolicyAlgorithm, flat
from rlfoundations.rollout import Batch
from rlfoundations.settings import ReinforceSettings


class Reinforce(OnPolicyAlgorithm[ReinforceSettings]):
    """Monte Carlo policy gradient: whole episodes, one gradient step per batch."""

    name: ClassVar[str] = "reinforce"
    collection = "episodes"
    metrics = ("loss", "grad_norm", "entropy", "value_loss", "lr")

    def uses_critic(self) -> bool:
        return self.s.baseline == "value"

    def learn(self, batch: Batch, budget_left: float) -> dict[str, float]:
        s = self.s
        _, G, _ = self.advantages(batch, gae_lambda=1.0)  # G_t (bootstrapped if cut)
        obs, actions, returns = flat(batch, G)
        weights = returns  # G_t, or G_t - b with a baseline
        value_loss = None
        if s.baseline == "mean":
            weights = returns - returns.mean()
        elif self.value is not None:
            values = self.value(obs)
            value_loss = (values - returns).pow(2).mean()
            weights = returns - values.detach()
        if s.normalize_returns:
            weights = normalize(weights)
        log_prob, entropy = self.policy.log_prob_entropy(obs, actions)
        if s.loss_reduction == "sum":
            pg_loss = -(log_prob * weights).sum() / s.episodes_per_update
        else:
            pg_loss = -(log_prob * weights).mean()
        entropy = entropy.detach().mean() if not s.ent_coef else entropy.mean()
        norm = self.step(self.loss(pg_loss, value_loss, entropy))
        return {"loss": pg_loss.item(), "grad_norm": norm, "entropy": entropy.item(),
                "value_loss": float("nan") if value_loss is None else value_loss.item()}
