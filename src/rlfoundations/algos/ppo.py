"""Proximal policy optimization (Schulman et al. 2017), clipped objective.

For each rollout, ``n_epochs`` passes over shuffled minibatches of

    r_t(theta) = pi_theta(a_t|s_t) / pi_theta_old(a_t|s_t)
    L^CLIP     = - mean_t min(r_t A_t, clip(r_t, 1 - eps, 1 + eps) A_t)
    L^VF       = mean_t (V_phi(s_t) - R_t)^2      (optionally clipped around V_old)
    L          = L^CLIP + vf_coef L^VF - ent_coef mean_t H[pi_theta(.|s_t)]

with A_t from GAE(gamma, lambda) (normalized per minibatch), R_t = A_t + V_old(s_t)
(with ``recompute_advantages``, A_t and R_t from the current critic before every epoch but
the first, while pi_old and V_old stay the rollout's), gradient-norm clipping, optional
linear annealing of lr and eps, and an optional early stop of the epochs once the
approximate KL(pi_old || pi) exceeds 1.5 target_kl. The optional value clipping is
Stable-Baselines3's: V is clipped to V_old +- clip_range_vf before the squared error (not
the max of clipped and unclipped errors, as in baselines).

Two paths take the same gradient steps: the autograd loop below (the reference) and, where
the networks allow (``fast_update``; a Gaussian MLP policy with a separate critic of the
same hidden sizes), ``rlfoundations.algos.ppo_fast``'s hand-written backward pass over both
networks stacked, 2 to 3x cheaper a step on one CPU core.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch

import rlfoundations.algos.ppo_fast as ppo_fast
from rlfoundations.advantages import normalize
from rlfoundations.algos.base import OnPolicyAlgorithm, explained_variance, flat, flat_arrays
from rlfoundations.rollout import Batch
from rlfoundations.settings import PPOSettings


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor,
                      clip_range: float) -> torch.Tensor:
    """L^CLIP = - mean min(r A, clip(r, 1 - eps, 1 + eps) A)."""
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip_range, 1.0 + clip_range) * advantages
    return -torch.min(unclipped, clipped).mean()


def clipped_value_loss(values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor,
                       clip_range_vf: float | None) -> torch.Tensor:
    """L^VF = mean (V - R)^2, with V first clipped to V_old +- clip_range_vf when set
    (Stable-Baselines3's rule; baselines takes the max of the clipped and unclipped errors)."""
    if clip_range_vf is not None:
        values = old_values + torch.clamp(values - old_values, -clip_range_vf, clip_range_vf)
    return (values - returns).pow(2).mean()


class PPO(OnPolicyAlgorithm[PPOSettings]):
    name: ClassVar[str] = "ppo"
    collection = "steps"
    metrics = ("loss", "pg_loss", "value_loss", "entropy", "approx_kl", "clip_fraction",
               "grad_norm", "lr", "clip_range", "epochs_run", "explained_variance")

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.fast: ppo_fast.StackedActorCritic | None = None
        """The stacked networks of the fast path (None: the autograd reference)."""
        self.fast_refused = ppo_fast.unsupported(self.policy, self.value, self.s)
        """Why the fast path does not apply (None: it does)."""
        if self.s.fast_update and self.fast_refused is None:
            assert isinstance(self.value, ppo_fast.ValueNetwork)
            self.fast = ppo_fast.StackedActorCritic(self.policy,  # type: ignore[arg-type]
                                                    self.value)
        self._adam_loaded = False

    def learn(self, batch: Batch, budget_left: float) -> dict[str, float]:
        s = self.s
        assert self.value is not None
        rewards = self.scaled_rewards(batch)  # once: the reward scaler's statistics move once
        advantages, returns, values = self.advantages(batch, s.gae_lambda, rewards)
        obs, actions, adv, ret, old_values = flat(batch, advantages, returns, values)
        clip = s.clip_range * (budget_left if s.anneal_clip else 1.0)
        m = len(obs)
        per_epoch = -(-m // s.batch_size)
        epochs = self._fast_epochs if self.fast is not None else self._epochs
        if self.fast is not None:  # the modules own the parameters (a restored snapshot too);
            self.fast.load()       # each epoch on the stacked networks stores them back
        old_log_prob = self._log_prob(obs, actions)  # pi_old: the policy that collected
        if not s.recompute_advantages:
            sums, norms, steps = epochs(obs, actions, old_log_prob, adv, ret, old_values, clip,
                                        s.n_epochs)
        else:  # A_t and R_t again before every pass, from the critic as the last pass left it
            sums, norms, steps = torch.zeros(6), 0.0, 0
            for epoch in range(s.n_epochs):
                if epoch:  # (the metrics below stay those of the rollout's critic)
                    adv_e, ret_e, _ = self.advantages(batch, s.gae_lambda, rewards)
                    adv, ret = flat_arrays(batch, adv_e, ret_e)
                e_sums, e_norms, e_steps = epochs(obs, actions, old_log_prob, adv, ret,
                                                  old_values, clip, 1)
                sums, norms, steps = sums + e_sums, norms + e_norms, steps + e_steps
                if e_steps < per_epoch:
                    break  # the target KL was exceeded: no more epochs
        names = ("loss", "pg_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")
        means = (sums / max(steps, 1)).tolist()
        return dict(zip(names, means, strict=True)) | {
            "grad_norm": norms / max(steps, 1), "clip_range": clip,
            "explained_variance": explained_variance(values[batch.valid], returns[batch.valid]),
            "epochs_run": steps / per_epoch}

    @torch.no_grad()
    def _log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi_old(a_t|s_t), on the path that takes the steps."""
        if self.fast is not None:
            return self.fast.log_prob(obs, actions)
        return self.policy.log_prob_entropy(obs, actions)[0]

    def _fast_epochs(self, obs: torch.Tensor, actions: torch.Tensor, old_log_prob: torch.Tensor,
                     adv: torch.Tensor, ret: torch.Tensor, old_values: torch.Tensor,
                     clip: float, n_epochs: int) -> tuple[torch.Tensor, float, int]:
        """``n_epochs`` passes on the stacked networks, which ``learn`` loaded from the
        modules; the modules get the new parameters back."""
        assert self.fast is not None
        fast = self.fast
        if not self._adam_loaded:
            fast.load_adam(self.optimizer)
            self._adam_loaded = True
        lr = self.optimizer.param_groups[0]["lr"]
        # Denormal floats (below 1.2e-38) as 0 during the update: on HalfCheetah-v5 (Adam's
        # moments of tiny gradients) they made it 15 to 25% slower. Only here, since the
        # flag is process-wide and a library call should not change a caller's arithmetic.
        # torch has no getter for the flag, so it is set back to off (the default).
        torch.set_flush_denormal(True)
        try:
            return ppo_fast.ppo_epochs(fast, obs, actions, old_log_prob, adv, ret, old_values,
                                       self.s, clip, lr, self.generator, n_epochs)
        finally:
            torch.set_flush_denormal(False)
            fast.store()

    def state_for_checkpoint(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        if self.fast is not None and self._adam_loaded:
            self.fast.store_adam(self.optimizer)  # the checkpoint is the same on either path
        return super().state_for_checkpoint()

    def load_checkpoint(self, tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
        super().load_checkpoint(tensors, state)
        self._adam_loaded = False  # the fast path reads Adam's state again at its next update

    def _epochs(self, obs: torch.Tensor, actions: torch.Tensor, old_log_prob: torch.Tensor,
                adv: torch.Tensor, ret: torch.Tensor, old_values: torch.Tensor, clip: float,
                n_epochs: int) -> tuple[torch.Tensor, float, int]:
        """The reference: ``n_epochs`` passes with autograd through the modules,
        ``torch.optim.Adam``; (sums of the six losses and statistics, the sum of gradient
        norms, gradient steps)."""
        s, value = self.s, self.value
        assert value is not None
        m = len(obs)
        sums = torch.zeros(6)
        norms = 0.0
        steps = 0
        for _ in range(n_epochs):
            perm = torch.randperm(m, generator=self.generator)
            for start in range(0, m, s.batch_size):
                idx = perm[start:start + s.batch_size]
                o = obs[idx]
                log_prob, entropy = self.policy.log_prob_entropy(o, actions[idx])
                log_ratio = log_prob - old_log_prob[idx]
                ratio = log_ratio.exp()
                mb_advantages = adv[idx]
                if s.normalize_advantage:
                    mb_advantages = normalize(mb_advantages)
                pg_loss = clipped_surrogate(ratio, mb_advantages, clip)
                value_loss = clipped_value_loss(value(o), old_values[idx], ret[idx],
                                                s.clip_range_vf)
                entropy = entropy.mean()
                loss = self.loss(pg_loss, value_loss, entropy)
                norms += self.step(loss)
                steps += 1
                with torch.no_grad():
                    approx_kl = ((ratio - 1.0) - log_ratio).mean()
                    clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
                    sums += torch.stack([loss, pg_loss, value_loss, entropy, approx_kl,
                                         clip_fraction])
                if s.target_kl is not None and approx_kl.item() > 1.5 * s.target_kl:
                    break
            else:
                continue
            break  # the target KL was exceeded: no more epochs
        return sums, norms, steps
