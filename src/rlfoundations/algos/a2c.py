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
from rlfoundations.algos.common import flat, grad_norm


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
        s = self.s
        adv, returns, _ = self.advantages(batch)
        if s.normalize_advantage:
            adv = normalize(adv, batch.valid)
        obs, actions, adv_t, ret_t = flat(batch, adv, returns)
        log_prob, entropy = self.policy.log_prob_entropy(obs, actions)
        pg_loss = -(log_prob * adv_t).mean()
        value_loss = (self.value(obs) - ret_t).pow(2).mean()
        ent = entropy.mean()
        loss = pg_loss + s.vf_coef * value_loss - s.ent_coef * ent
        lr = self.lr_now()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = grad_norm(self.params, s.max_grad_norm)
        self.optimizer.step()
        self.env_steps += batch.num_steps
        return {"loss": loss.item(), "pg_loss": pg_loss.item(), "value_loss": value_loss.item(),
                "entropy": ent.item(), "grad_norm": norm, "lr": lr}
