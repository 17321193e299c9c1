"""Advantage actor-critic (A2C; Mnih et al. 2016, synchronous).

One gradient step per rollout of n_steps x num_envs on

    L = - mean_t log pi_theta(a_t|s_t) A_t + vf_coef mean_t (V_phi(s_t) - R_t)^2
        - ent_coef mean_t H[pi_theta(.|s_t)]

with A_t from GAE(gamma, lambda) and R_t = A_t + V(s_t). gae_lambda = 1 is REINFORCE
with a learned baseline and bootstrapped truncation; gae_lambda = 0 is TD(0) actor-critic.
Adam replaces the RMSprop of the paper and of Stable-Baselines3 (one optimizer for all).
"""

from __future__ import annotations

from dataclasses import dataclass

from rlfoundations.advantages import normalize
from rlfoundations.algos.actor_critic import ActorCritic, ActorCriticSettings
from rlfoundations.algos.common import flat


@dataclass
class A2CSettings(ActorCriticSettings):
    """A2C; defaults follow Stable-Baselines3's A2C (with Adam)."""

    num_envs: int = 8
    n_steps: int = 5
    lr: float = 7e-4
    gae_lambda: float = 1.0
    normalize_advantage: bool = False


class A2C(ActorCritic):
    metrics = ("loss", "pg_loss", "value_loss", "entropy", "grad_norm", "lr")

    def update(self, batch) -> dict[str, float]:
        advantages, returns, _ = self.advantages(batch)
        obs, actions, advantages, returns = flat(batch, advantages, returns)
        if self.s.normalize_advantage:
            advantages = normalize(advantages)
        log_prob, entropy = self.policy.log_prob_entropy(obs, actions)
        pg_loss = -(log_prob * advantages).mean()
        value_loss = (self.value(obs) - returns).pow(2).mean()
        entropy = entropy.mean()
        loss = self.loss(pg_loss, value_loss, entropy)
        lr = self.set_lr()
        norm = self.step(loss)
        self.env_steps += batch.num_steps
        return {"loss": loss.item(), "pg_loss": pg_loss.item(), "value_loss": value_loss.item(),
                "entropy": entropy.item(), "grad_norm": norm, "lr": lr}
