"""Advantage actor-critic (A2C; Mnih et al. 2016, synchronous).

One gradient step per rollout of n_steps x num_envs on

    L = - mean_t log pi_theta(a_t|s_t) A_t + vf_coef mean_t (V_phi(s_t) - R_t)^2
        - ent_coef mean_t H[pi_theta(.|s_t)]

with A_t from GAE(gamma, lambda) and R_t = A_t + V(s_t). gae_lambda = 1 is REINFORCE
with a learned baseline and bootstrapped truncation; gae_lambda = 0 is TD(0) actor-critic.
Adam replaces the RMSprop of the paper and of Stable-Baselines3 (one optimizer for all).
"""

from __future__ import annotations

from typing import ClassVar

from rlfoundations.advantages import normalize
from rlfoundations.algos.base import OnPolicyAlgorithm, explained_variance, flat
from rlfoundations.rollout import Batch
from rlfoundations.settings import A2CSettings


class A2C(OnPolicyAlgorithm[A2CSettings]):
    name: ClassVar[str] = "a2c"
    collection = "steps"
    metrics = ("loss", "pg_loss", "value_loss", "entropy", "grad_norm", "lr",
               "explained_variance")

    def learn(self, batch: Batch, budget_left: float) -> dict[str, float]:
        advantages, returns, values = self.advantages(batch, self.s.gae_lambda)
        obs, actions, adv, ret = flat(batch, advantages, returns)
        if self.s.normalize_advantage:
            adv = normalize(adv)
        log_prob, entropy = self.policy.log_prob_entropy(obs, actions)
        pg_loss = -(log_prob * adv).mean()
        assert self.value is not None
        value_loss = (self.value(obs) - ret).pow(2).mean()
        entropy = entropy.mean()
        loss = self.loss(pg_loss, value_loss, entropy)
        norm = self.step(loss)
        return {"loss": loss.item(), "pg_loss": pg_loss.item(), "value_loss": value_loss.item(),
                "entropy": entropy.item(), "grad_norm": norm,
                "explained_variance": explained_variance(values[batch.valid],
                                                         returns[batch.valid])}
