"""Soft actor-critic (Haarnoja et al. 2018), with the entropy temperature learned.

SAC maximizes return plus entropy, E[sum_t gamma^t (r_t + alpha H[pi(.|s_t)])]. Its
critics learn the soft Bellman equation, the lesson's Bellman backup with the policy's
entropy added to V,

    V(s')  = E_{a' ~ pi(.|s')} [ min_k Q'_k(s', a') - alpha log pi(a'|s') ]
    y      = R + discount * (1 - terminated) * V(s')           (clipped double-Q: min_k)
    L_Q    = 1/2 sum_k E[(Q_k(s, a) - y)^2]

and its actor makes the policy improvement step of that equation: it moves pi towards
exp(Q(s, .)/alpha) / Z(s), by minimizing

    L_pi   = E_{a ~ pi(.|s)} [ alpha log pi(a|s) - min_k Q_k(s, a) ]

which is KL(pi || exp(Q/alpha)/Z) up to a constant. That is the continuous form of the
lesson's softmax(Q/tau) policy, tau = alpha; the tabular form, soft value iteration, is in
``rlfoundations.td.exact``. With ``ent_coef`` auto, alpha follows the target entropy H*:

    L_alpha = -E[ log alpha (log pi(a|s) + H*) ],   H* = -dim(A) by default.

The order of one gradient step is Stable-Baselines3's: the actor samples a ~ pi(.|s) once;
alpha's step; the critics' step; the actor's step through the updated critics; the
targets' Polyak step every ``target_update_interval`` gradient steps.

Two paths take the same step: the fast one (``fast_update``, ``offpolicy_fast.SACStep``)
writes the backward pass out, over stacked critics and flat parameter buffers, and keeps the
critics' parameters out of the actor's backward pass (only dQ/da is needed); the reference
(``fast_update=False``, or ``RLF_REFERENCE``) is autograd: it runs the critics one at a time
and backpropagates the actor's loss into their parameters too, whose gradients the critics'
next step then clears, as Stable-Baselines3 does.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

import rlfoundations.algos.offpolicy_fast as offpolicy_fast
from rlfoundations.algos.offpolicy import OffPolicyAlgorithm, frozen_copy, polyak
from rlfoundations.qnets import (
    SquashedActor,
    SquashedGaussianPolicy,
    TwinQ,
    policy_hidden,
    unit_box,
)
from rlfoundations.settings import SACSettings


class LogAlpha(nn.Module):
    """log alpha, the entropy temperature's logarithm (learned as a network is)."""

    def __init__(self, alpha: float):
        super().__init__()
        self.value = nn.Parameter(torch.tensor(math.log(alpha), dtype=torch.float32))


class SAC(OffPolicyAlgorithm[SACSettings]):
    name: ClassVar[str] = "sac"
    metrics = ("q_loss", "actor_loss", "alpha", "alpha_loss", "q_mean", "entropy",
               "grad_steps", "lr")

    def build(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        s = self.s
        low, high = unit_box(action_space)
        hidden = policy_hidden("sac", s.hidden)
        self.act_dim = len(low)
        self.policy = SquashedGaussianPolicy(self.obs_dim, self.act_dim, hidden,
                                             s.activation, low, high)
        self.q = TwinQ(self.obs_dim, self.act_dim, hidden, s.activation)
        self.q_target = frozen_copy(self.q)
        self.auto_alpha = s.ent_coef == "auto"
        alpha0 = s.ent_coef_init if s.ent_coef == "auto" else float(s.ent_coef)
        self.log_alpha = LogAlpha(alpha0)
        self.target_entropy = (-float(self.act_dim) if s.target_entropy == "auto"
                               else float(s.target_entropy))
        self.flat = {name: offpolicy_fast.flatten(m) for name, m in (
            ("policy", self.policy), ("q", self.q), ("q_target", self.q_target),
            ("log_alpha", self.log_alpha))}
        """Each module's flat buffer, by name: its parameters are views of it (either path)."""
        self.fast_refused = offpolicy_fast.unsupported(self.policy, self.q)
        """Why the fast step does not compute these networks (None: it does)."""

    def make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts = {"actor": self.adam(list(self.policy.parameters())),
                "critic": self.adam(list(self.q.parameters()))}
        if self.auto_alpha:
            opts["alpha"] = self.adam(list(self.log_alpha.parameters()))
        return opts

    def make_actor(self, rng: np.random.Generator) -> SquashedActor:
        return SquashedActor(self.policy, rng)

    def modules(self) -> dict[str, nn.Module]:
        return {"policy": self.policy, "q": self.q, "log_alpha": self.log_alpha}

    def targets(self) -> dict[str, nn.Module]:
        return {"q_target": self.q_target}

    autograd_batched = False
    """The autograd step with the critics as one batched product (the earlier fast path,
    which ``benchmarks/offpolicy_update.py`` times beside the others); False: one by one."""

    def critics(self, q: TwinQ, obs: torch.Tensor, actions: torch.Tensor,
                detach_params: bool = False) -> torch.Tensor:
        """Q_k(s, a), (K, B), for the autograd step: one by one (or batched)."""
        if self.autograd_batched:
            return q(obs, actions, detach_params)
        return q.forward_reference(obs, actions)

    def learn_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        targets_due = (self.grad_steps + 1) % self.s.target_update_interval == 0
        return self.fast_or_reference_step(data, offpolicy_fast.SACStep, targets_due)

    def reference_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """The autograd step (the module docstring's order)."""
        obs, next_obs = data["obs"], data["next_obs"]
        actions_pi, log_prob = self.policy.sample(obs)
        out: dict[str, float] = {}
        if self.auto_alpha:  # L_alpha = -E[log alpha (log pi + H*)]
            alpha_loss = -(self.log_alpha.value * (log_prob.detach() + self.target_entropy)
                           ).mean()
            self.step("alpha", alpha_loss, list(self.log_alpha.parameters()))
            out["alpha_loss"] = float(alpha_loss.detach())
        alpha = self.log_alpha.value.detach().exp()
        with torch.no_grad():  # y = R + discount (1 - term) (min_k Q'_k(s', a') - alpha log pi)
            next_actions, next_log_prob = self.policy.sample(next_obs)
            next_q = self.critics(self.q_target, next_obs, next_actions).min(0).values
            v_next = next_q - alpha * next_log_prob
            y = data["rewards"] + data["discounts"] * data["not_done"] * v_next
        q = self.critics(self.q, obs, data["actions"])
        q_loss = 0.5 * ((q - y) ** 2).mean(1).sum()  # 1/2 sum_k E[(Q_k - y)^2]
        self.step("critic", q_loss, list(self.q.parameters()))
        # L_pi = E[alpha log pi(a|s) - min_k Q_k(s, a)], a ~ pi(.|s) as sampled above
        q_pi = self.critics(self.q, obs, actions_pi, detach_params=True).min(0).values
        actor_loss = (alpha * log_prob - q_pi).mean()
        self.step("actor", actor_loss, list(self.policy.parameters()))
        if (self.grad_steps + 1) % self.s.target_update_interval == 0:
            polyak(self.q_target, self.q, self.s.tau)
        return out | {"q_loss": float(q_loss.detach()), "actor_loss": float(actor_loss.detach()),
                      "alpha": float(alpha), "q_mean": float(q.detach().mean()),
                      "entropy": float(-log_prob.detach().mean())}
