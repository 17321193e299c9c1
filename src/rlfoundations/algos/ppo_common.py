"""What PPO's two update paths share: the rollout's tensors they read, what their passes of
minibatch steps return, and the one target-KL stop.

The paths are ``PPO._epochs`` (``algos/ppo.py``: autograd through the modules, the reference)
and ``ppo_fast.ppo_epochs`` (``algos/ppo_fast.py``: the hand-written backward pass); both
take the same steps, so both ask :func:`target_kl_exceeded` the same question at the same
point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

KL_STOP_FACTOR = 1.5
"""The early stop's margin over ``target_kl`` (Stable-Baselines3's 1.5)."""


@dataclass(slots=True)
class RolloutTensors:
    """One rollout's transitions flattened to M samples, or one minibatch of them:

        obs           (M, obs_dim)   s_t
        actions       (M, act_dim)   a_t ((M,) for a discrete policy)
        old_log_prob  (M,)           log pi_old(a_t|s_t), of the policy that collected
        advantages    (M,)           A_t
        returns       (M,)           R_t
        old_values    (M,)           V_old(s_t), the critic's values at collection
    """

    obs: torch.Tensor
    actions: torch.Tensor
    old_log_prob: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    old_values: torch.Tensor

    def __len__(self) -> int:
        return len(self.obs)

    def take(self, idx: torch.Tensor) -> RolloutTensors:
        """The samples at ``idx`` (a minibatch)."""
        return RolloutTensors(self.obs[idx], self.actions[idx], self.old_log_prob[idx],
                              self.advantages[idx], self.returns[idx], self.old_values[idx])


@dataclass
class EpochStats:
    """What passes of minibatch steps return: ``sums`` (6,) of loss, pg_loss, value_loss,
    entropy, approx_kl and clip_fraction over the steps; ``grad_norms``, the sum of the
    gradient norms before clipping; ``steps`` taken; ``stopped``, whether the target KL
    ended them (:func:`target_kl_exceeded`). ``a + b``: the passes of ``a``, then ``b``."""

    sums: torch.Tensor = field(default_factory=lambda: torch.zeros(6))
    grad_norms: float = 0.0
    steps: int = 0
    stopped: bool = False

    def __add__(self, other: EpochStats) -> EpochStats:
        return EpochStats(self.sums + other.sums, self.grad_norms + other.grad_norms,
                          self.steps + other.steps, self.stopped or other.stopped)


def target_kl_exceeded(approx_kl: torch.Tensor, target_kl: float | None) -> bool:
    """PPO's early stop: whether approx_kl > 1.5 target_kl (never with ``target_kl`` None).

    ``approx_kl`` is the minibatch's mean of (r - 1) - log r, r = pi(a|s) / pi_old(a|s)
    (Schulman's k3 estimate of KL(pi_old || pi)), from the forward pass of the gradient step
    just taken, so of the policy before that step. The rule, on both paths: take the
    minibatch's step, then ask; once the answer is True the update takes no more steps (not
    the rest of the epoch, nor any later epoch, with ``recompute_advantages`` too), and the
    step just taken counts in the metrics.

    How it differs from Stable-Baselines3: SB3 computes the same estimate at the same point
    (before the optimizer step, with the same 1.5) but asks before stepping, so the minibatch
    that exceeds the threshold is not stepped. An update stopped here has taken one gradient
    step more than SB3's would; with ``target_kl`` None (the default) they do not differ.
    """
    return target_kl is not None and approx_kl.item() > KL_STOP_FACTOR * target_kl
