"""What A2C and PPO share: a policy and a value network, fixed-length rollouts of
``n_steps`` x ``num_envs``, and GAE(gamma, lambda) advantages (``rlfoundations.advantages``).
They differ only in their loss and how many gradient steps they take on a batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rlfoundations.advantages import gae
from rlfoundations.algos.common import adam, grad_norm, make_value, unique_parameters, values_of
from rlfoundations.nn import NumpyActor, policy_for
from rlfoundations.rollout import Batch, Collector
from rlfoundations.settings import TrainSettings, require


@dataclass
class ActorCriticSettings(TrainSettings):
    """Settings of the actor-critic family."""

    total_timesteps: int = 100_000
    """Env steps to train for (the budget)."""
    n_steps: int = 128
    """Steps per env in each rollout (a batch holds n_steps x num_envs transitions)."""
    gae_lambda: float = 0.95
    """GAE lambda: 1 is Monte Carlo minus V(s), 0 is the TD(0) residual."""
    vf_coef: float = 0.5
    """Weight of the value loss (mean squared error to the GAE returns)."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    max_grad_norm: float | None = 0.5
    """Clip the gradient's global norm to this (None: no clipping)."""
    normalize_advantage: bool = True
    """Normalize advantages, (A - mean) / (std + 1e-8): per minibatch in PPO, per batch in
    A2C."""
    anneal_lr: bool = False
    """Decay the learning rate linearly to 0 over total_timesteps."""
    shared_trunk: bool = False
    """Value head on the policy's hidden layers instead of its own network."""
    vf_hidden: tuple[int, ...] = (64, 64)
    """Hidden sizes of the separate value network."""
    reward_scale: float = 1.0
    """Multiply rewards by this for learning (values, advantages); logged returns stay raw."""

    def validate(self) -> None:
        super().validate()
        require(self, ">= 1", "total_timesteps", "n_steps")
        require(self, "> 0", "reward_scale", "max_grad_norm")
        require(self, ">= 0", "vf_coef", "ent_coef")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda must be in [0, 1], got {self.gae_lambda}")


class ActorCritic:
    """Policy pi_theta and critic V_phi, trained from rollouts of fixed length."""

    metrics: tuple[str, ...] = ()

    def __init__(self, s: ActorCriticSettings, observation_space, action_space,
                 rng: np.random.Generator):
        self.s = s
        self.policy = policy_for(s, observation_space, action_space)
        self.value = make_value(self.policy, observation_space.shape[0], s.vf_hidden,
                                s.activation, s.shared_trunk)
        self.params = unique_parameters(self.policy, self.value)
        self.optimizer = adam(self.params, s.lr)
        self.actor = NumpyActor(self.policy, rng, action_space)
        self.generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        self.env_steps = 0

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"policy": self.policy, "value": self.value}

    def finished(self, env_steps: int) -> bool:
        return env_steps >= self.s.total_timesteps

    def collect(self, collector: Collector) -> Batch:
        return collector.steps(self.s.n_steps)

    def budget_left(self) -> float:
        """The fraction of total_timesteps still to go, in [0, 1] (for annealing)."""
        return max(0.0, 1.0 - self.env_steps / self.s.total_timesteps)

    def set_lr(self) -> float:
        """Set and return lr, annealed linearly to 0 over the budget when asked."""
        lr = self.s.lr * (self.budget_left() if self.s.anneal_lr else 1.0)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        return lr

    def loss(self, pg_loss: torch.Tensor, value_loss: torch.Tensor,
             entropy: torch.Tensor) -> torch.Tensor:
        """L = L^PG + vf_coef L^VF - ent_coef H."""
        return pg_loss + self.s.vf_coef * value_loss - self.s.ent_coef * entropy

    def step(self, loss: torch.Tensor) -> float:
        """One optimizer step on ``loss``; the gradient norm before clipping."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = grad_norm(self.params, self.s.max_grad_norm)
        self.optimizer.step()
        return norm

    def advantages(self, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """GAE advantages, value targets and V(s_t), each (T, N)."""
        v = values_of(self.value, batch.obs)
        rewards = batch.rewards * self.s.reward_scale
        advantages, returns = gae(rewards, v[:-1], v[1:], batch.terminated, batch.truncated,
                                  self.s.gamma, self.s.gae_lambda)
        return advantages, returns, v[:-1]
