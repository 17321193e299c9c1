"""Twin delayed DDPG (Fujimoto et al. 2018).

A deterministic actor mu_theta(s) and two critics. Three changes to DDPG, each against the
overestimation that a max (here: following the actor's argmax) puts into a learned Q:

    clipped double Q     y = R + discount * (1 - terminated) * min_k Q'_k(s', a')
    target smoothing     a' = clip(mu'(s') + clip(eps, -c, c), -1, 1),  eps ~ N(0, sigma'^2)
    delayed updates      the actor and the targets move once every ``policy_delay`` critic
                         steps; the actor's loss is L_mu = -E[Q_1(s, mu_theta(s))]

Exploration adds N(0, sigma^2) to mu(s) (``action_noise``), clipped to the action box.
The fast path (``fast_update``, ``offpolicy_fast.TD3Step``) writes the backward pass out,
over stacked critics and flat parameter buffers, and keeps the critics' parameters out of
the actor's backward pass; the reference (``fast_update=False``, or ``RLF_REFERENCE``) is
autograd: it runs the critics one by one and lets the actor's loss reach them (their
gradients are cleared by the next critic step).
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

import rlfoundations.algos.offpolicy_fast as offpolicy_fast
from rlfoundations.algos.offpolicy import OffPolicyAlgorithm, frozen_copy, polyak
from rlfoundations.qnets import DeterministicPolicy, NoisyActor, TwinQ, policy_hidden, unit_box
from rlfoundations.settings import TD3Settings


class TD3(OffPolicyAlgorithm[TD3Settings]):
    name: ClassVar[str] = "td3"
    metrics = ("q_loss", "actor_loss", "q_mean", "grad_steps", "lr")

    def build(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        s = self.s
        low, high = unit_box(action_space)
        hidden = policy_hidden("td3", s.hidden)
        act_dim = len(low)
        self.policy = DeterministicPolicy(self.obs_dim, act_dim, hidden, s.activation, low,
                                          high)
        self.policy_target = frozen_copy(self.policy)
        self.q = TwinQ(self.obs_dim, act_dim, hidden, s.activation)
        self.q_target = frozen_copy(self.q)
        self.flat = {name: offpolicy_fast.flatten(m) for name, m in (
            ("policy", self.policy), ("policy_target", self.policy_target), ("q", self.q),
            ("q_target", self.q_target))}
        """Each module's flat buffer, by name: its parameters are views of it (either path)."""
        self.fast_refused = offpolicy_fast.unsupported(self.policy, self.q)
        """Why the fast step does not compute these networks (None: it does)."""

    def make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.adam(list(self.policy.parameters())),
                "critic": self.adam(list(self.q.parameters()))}

    def make_actor(self, rng: np.random.Generator) -> NoisyActor:
        actor = NoisyActor(self.policy, rng)
        actor.sigma = self.s.action_noise
        return actor

    def modules(self) -> dict[str, nn.Module]:
        return {"policy": self.policy, "q": self.q}

    def targets(self) -> dict[str, nn.Module]:
        return {"policy_target": self.policy_target, "q_target": self.q_target}

    autograd_batched = False
    """The autograd step with the critics as one batched product (the earlier fast path,
    which ``benchmarks/offpolicy_update.py`` times beside the others); False: one by one."""

    def learn_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        actor_due = (self.grad_steps + 1) % self.s.policy_delay == 0
        return self.fast_or_reference_step(data, offpolicy_fast.TD3Step, actor_due)

    def reference_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """The autograd step (the module docstring's order)."""
        s, obs = self.s, data["obs"]
        fast = self.autograd_batched
        critics = (lambda q, o, a: q(o, a)) if fast else (
            lambda q, o, a: q.forward_reference(o, a))
        with torch.no_grad():
            mu_next = self.policy_target(data["next_obs"])
            noise = (torch.randn_like(mu_next) * s.target_policy_noise).clamp(
                -s.target_noise_clip, s.target_noise_clip)
            next_actions = (mu_next + noise).clamp(-1.0, 1.0)
            next_q = critics(self.q_target, data["next_obs"], next_actions).min(0).values
            y = data["rewards"] + data["discounts"] * data["not_done"] * next_q
        q = critics(self.q, obs, data["actions"])
        q_loss = ((q - y) ** 2).mean(1).sum()  # sum_k E[(Q_k - y)^2]
        self.step("critic", q_loss, list(self.q.parameters()))
        out = {"q_loss": float(q_loss.detach()), "q_mean": float(q.detach().mean())}
        if (self.grad_steps + 1) % s.policy_delay == 0:
            mu = self.policy(obs)
            q1 = (self.q(obs, mu, detach_params=True, first=1)[0] if fast
                  else self.q.forward_reference(obs, mu)[0])
            actor_loss = -q1.mean()  # L_mu = -E[Q_1(s, mu(s))]
            self.step("actor", actor_loss, list(self.policy.parameters()))
            polyak(self.q_target, self.q, s.tau)
            polyak(self.policy_target, self.policy, s.tau)
            out["actor_loss"] = float(actor_loss.detach())
        return out
