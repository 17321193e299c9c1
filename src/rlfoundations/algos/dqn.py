"""Deep Q-network (Mnih et al. 2015), with Double DQN (van Hasselt et al. 2016) as a setting.

Q_phi(s, .) is one network with an output per action; the behaviour is epsilon-greedy
around the lesson's greedy policy argmax_a Q(s, a), epsilon falling linearly from
``exploration_initial_eps`` to ``exploration_final_eps`` over ``exploration_fraction`` of the
budget. The Bellman optimality backup, on a sample, with a target network Q':

    DQN         y = R + discount * (1 - terminated) * max_a' Q'(s', a')
    Double DQN  y = R + discount * (1 - terminated) * Q'(s', argmax_a' Q(s', a'))
    L(phi)      = E[ huber(Q_phi(s, a) - y) ]   (or the squared error)

The target network is copied (tau = 1) or Polyak-averaged every ``target_update_interval``
env steps, as Stable-Baselines3 counts them; gradients are clipped to ``max_grad_norm``.

Two paths take the same step: the fast one (``fast_update``, ``offpolicy_fast.DQNStep``)
writes the backward pass out on a flat parameter buffer with a fused Adam; the reference
(``fast_update=False``, or ``RLF_REFERENCE``) is autograd.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import rlfoundations.algos.offpolicy_fast as offpolicy_fast
from rlfoundations.algos.offpolicy import OffPolicyAlgorithm, frozen_copy, polyak
from rlfoundations.nn import CategoricalPolicy
from rlfoundations.qnets import EpsilonGreedyActor, policy_hidden
from rlfoundations.settings import DQNSettings


class DQN(OffPolicyAlgorithm[DQNSettings]):
    name: ClassVar[str] = "dqn"
    metrics = ("q_loss", "q_mean", "epsilon", "grad_norm", "grad_steps", "lr")

    def build(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        if not isinstance(action_space, gym.spaces.Discrete):
            raise TypeError(f"DQN needs a Discrete action space, got {action_space}; for a "
                            "Box, train sac or td3")
        hidden = policy_hidden("dqn", self.s.hidden)
        self.policy = CategoricalPolicy(self.obs_dim, int(action_space.n), hidden,
                                        self.s.activation)
        self.q_target = frozen_copy(self.policy)
        self._targets_at = 0  # env steps of the last target update
        self.flat = {name: offpolicy_fast.flatten(m) for name, m in (
            ("policy", self.policy), ("q_target", self.q_target))}
        """Each module's flat buffer, by name: its parameters are views of it (either path)."""
        self.fast_refused = offpolicy_fast.unsupported(self.policy)

    def make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"q": self.adam(list(self.policy.parameters()))}

    def make_actor(self, rng: np.random.Generator) -> EpsilonGreedyActor:
        return EpsilonGreedyActor(self.policy, rng)

    def modules(self) -> dict[str, nn.Module]:
        return {"policy": self.policy}

    def targets(self) -> dict[str, nn.Module]:
        return {"q_target": self.q_target}

    def epsilon(self) -> float:
        """Linear from the initial to the final epsilon over exploration_fraction of the
        budget, then constant."""
        s = self.s
        span = s.exploration_fraction * s.total_timesteps
        progress = 1.0 if span == 0 else min(1.0, self.env_steps / span)
        return s.exploration_initial_eps + progress * (s.exploration_final_eps
                                                       - s.exploration_initial_eps)

    def before_steps(self) -> None:
        assert isinstance(self.actor, EpsilonGreedyActor)
        self.actor.epsilon = self.epsilon()
        # the target follows every target_update_interval env steps (checked per round)
        interval = self.s.target_update_interval
        if self.env_steps - self._targets_at >= interval:
            polyak(self.q_target, self.policy, self.s.tau)
            self._targets_at = self.env_steps // interval * interval

    def learn_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        out = self.fast_or_reference_step(data, offpolicy_fast.DQNStep, False)
        out["epsilon"] = self.epsilon()
        return out

    def reference_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """The autograd step (the module docstring's backup and loss)."""
        s = self.s
        with torch.no_grad():
            next_q = self.q_target(data["next_obs"])
            if s.double_q:
                best = self.policy(data["next_obs"]).argmax(-1, keepdim=True)
                v_next = next_q.gather(-1, best).squeeze(-1)
            else:
                v_next = next_q.max(-1).values
            y = data["rewards"] + data["discounts"] * data["not_done"] * v_next
        q = self.policy(data["obs"]).gather(-1, data["actions"].long().unsqueeze(-1)).squeeze(-1)
        loss = F.smooth_l1_loss(q, y) if s.loss == "huber" else F.mse_loss(q, y)
        norm = self.step("q", loss, list(self.policy.parameters()), norm=True)
        return {"q_loss": float(loss.detach()), "q_mean": float(q.detach().mean()),
                "grad_norm": norm}

    def extra_state(self) -> dict[str, Any]:
        return {"targets_at": self._targets_at}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self._targets_at = int(state["targets_at"])
