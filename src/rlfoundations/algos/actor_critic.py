"""What A2C and PPO share: a policy and a value network, fixed-length rollouts of
``n_steps`` x ``num_envs``, and GAE(gamma, lambda) advantages (``rlfoundations.advantages``).
They differ only in their loss and how many gradient steps they take on a batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rlfoundations.advantages import gae
from rlfoundations.algos.common import adam, make_value, unique_parameters, values_of
from rlfoundations.nn import NumpyActor, make_policy
from rlfoundations.rollout import Batch, Collector
from rlfoundations.settings import TrainSettings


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
    """Normalize advantages (per minibatch): (A - mean) / (std + 1e-8)."""
    anneal_lr: bool = False
    """Decay the learning rate linearly to 0 over total_timesteps."""
    shared_trunk: bool = False
    """Value head on the policy's hidden layers instead of its own network."""
    vf_hidden: tuple[int, ...] = (64, 64)
    """Hidden sizes of the separate value network."""
    log_std_init: float = 0.0
    """Initial log standard deviation of a Gaussian policy."""
    reward_scale: float = 1.0
    """Multiply rewards by this for learning (values, advantages); logged returns stay raw."""

    def validate(self) -> None:
        super().validate()
        for name in ("total_timesteps", "n_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        if not self.reward_scale > 0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")
        if self.max_grad_norm is not None and self.max_grad_norm <= 0:
            raise ValueError(f"max_grad_norm must be > 0 or None, got {self.max_grad_norm}")


class ActorCritic:
    """Policy pi_theta and critic V_phi, trained from rollouts of fixed length."""

    metrics: tuple[str, ...] = ()

    def __init__(self, s: ActorCriticSettings, observation_space, action_space,
                 rng: np.random.Generator):
        self.s = s
        self.policy = make_policy(observation_space, action_space, s.hidden, s.activation,
                                  s.policy, s.log_std_init)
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

    def lr_now(self) -> float:
        """lr, times the fraction of the budget left when annealing."""
        if not self.s.anneal_lr:
            return self.s.lr
        return self.s.lr * max(0.0, 1.0 - self.env_steps / self.s.total_timesteps)

    def advantages(self, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """GAE advantages, value targets and V(s_t), each (T, N)."""
        v = values_of(self.value, batch.obs)
        rewards = batch.rewards * self.s.reward_scale
        adv, returns = gae(rewards, v[:-1], v[1:], batch.terminated, batch.truncated,
                           self.s.gamma, self.s.gae_lambda)
        return adv, returns, v[:-1]
