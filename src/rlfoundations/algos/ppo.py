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
approximate KL(pi_old || pi) exceeds 1.5 target_kl (after that minibatch's step, where
Stable-Baselines3 stops before it: ``ppo_common.target_kl_exceeded``). The optional value
clipping is Stable-Baselines3's: V is clipped to V_old +- clip_range_vf before the squared
error (not the max of clipped and unclipped errors, as in baselines).

Two paths take the same gradient steps: the autograd loop below (the reference) and, where
the networks allow (``fast_update``; a Gaussian MLP policy with a separate critic of the
same hidden sizes, ``ppo_fast.unsupported``), ``rlfoundations.algos.ppo_fast``'s
hand-written backward pass over both networks stacked, cheaper a step on the CPU
(``benchmarks/ppo_update.py``). ``rlfoundations.reference.forced()`` (``RLF_REFERENCE=1``,
``reference_paths()``) makes every update take the reference, as ``fast_update=False`` does.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch

import rlfoundations.algos.ppo_fast as ppo_fast
from rlfoundations import reference
from rlfoundations.advantages import normalize
from rlfoundations.algos.base import OnPolicyAlgorithm, explained_variance, flat, flat_arrays
from rlfoundations.algos.ppo_common import EpochStats, RolloutTensors, target_kl_exceeded
from rlfoundations.losses import clipped_surrogate, clipped_value_loss
from rlfoundations.rollout import Batch
from rlfoundations.settings import PPOSettings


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
        """Why the fast path does not apply to these networks and settings (None: it does)."""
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
        per_epoch = -(-len(obs) // s.batch_size)
        fast = self._fast_path()
        epochs = self._fast_epochs if fast is not None else self._epochs
        if fast is not None:  # the modules own the parameters (a restored snapshot too);
            fast.load()       # each epoch on the stacked networks stores them back
        with torch.no_grad():  # log pi_old(a_t|s_t), of the policy that collected
            old_log_prob = (fast.log_prob(obs, actions) if fast is not None
                            else self.policy.log_prob_entropy(obs, actions)[0])
        data = RolloutTensors(obs, actions, old_log_prob, adv, ret, old_values)
        if not s.recompute_advantages:
            stats = epochs(data, clip, s.n_epochs)
        else:  # A_t and R_t again before every pass, from the critic as the last pass left it
            stats = EpochStats()
            for epoch in range(s.n_epochs):
                if epoch:  # (the metrics below stay those of the rollout's critic)
                    adv_e, ret_e, _ = self.advantages(batch, s.gae_lambda, rewards)
                    adv, ret = flat_arrays(batch, adv_e, ret_e)
                    data = dataclasses.replace(data, advantages=adv, returns=ret)
                passed = epochs(data, clip, 1)
                stats += passed
                if passed.stopped:
                    break  # the target KL was exceeded: no more epochs
        names = ("loss", "pg_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")
        steps = max(stats.steps, 1)
        means = (stats.sums / steps).tolist()
        return dict(zip(names, means, strict=True)) | {
            "grad_norm": stats.grad_norms / steps, "clip_range": clip,
            "explained_variance": explained_variance(values[batch.valid], returns[batch.valid]),
            "epochs_run": stats.steps / per_epoch}

    def _fast_path(self) -> ppo_fast.StackedActorCritic | None:
        """The stacked networks where this update takes the fast path; None where it takes
        the reference: networks or settings it does not implement, ``fast_update=False``, or
        ``rlfoundations.reference.forced()``, asked at every update. Adam's state goes back
        to the optimizer when the reference takes over, so either path continues the other."""
        if self.fast is None or not reference.forced():
            return self.fast
        if self._adam_loaded:
            self.fast.store_adam(self.optimizer)
            self._adam_loaded = False  # read again if the fast path runs once more
        return None

    def _fast_epochs(self, data: RolloutTensors, clip: float, n_epochs: int) -> EpochStats:
        """``n_epochs`` passes on the stacked networks, which ``learn`` loaded from the
        modules; the modules get the new parameters back.

        Denormal floats (below 1.2e-38) count as 0 during these passes: Adam's moments of
        tiny gradients made the update slower on HalfCheetah-v5 (``benchmarks/ppo_update.py
        --denormals``). The flag is process-wide and torch has no getter for it, so it is set
        back to off (torch's default) in a ``finally``, on an exception too: a library call
        leaves a caller's arithmetic as it found it."""
        assert self.fast is not None
        fast = self.fast
        if not self._adam_loaded:
            fast.load_adam(self.optimizer)
            self._adam_loaded = True
        lr = self.optimizer.param_groups[0]["lr"]
        torch.set_flush_denormal(True)
        try:
            return ppo_fast.ppo_epochs(fast, data, self.s, clip, lr, self.generator, n_epochs)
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

    def _epochs(self, data: RolloutTensors, clip: float, n_epochs: int) -> EpochStats:
        """The reference: ``n_epochs`` passes of minibatch steps over ``data`` with autograd
        through the modules and ``torch.optim.Adam``, until the target KL stops them
        (``target_kl_exceeded``, after the step)."""
        s = self.s
        m = len(data)
        sums = torch.zeros(6)
        norms = 0.0
        steps = 0
        stopped = False
        for _ in range(n_epochs):
            perm = torch.randperm(m, generator=self.generator)
            for start in range(0, m, s.batch_size):
                mb = data.take(perm[start:start + s.batch_size])
                loss, terms = self._minibatch_loss(mb, clip)
                norms += self.step(loss)
                steps += 1
                sums += terms
                stopped = target_kl_exceeded(terms[4], s.target_kl)
                if stopped:
                    break
            if stopped:
                break
        return EpochStats(sums, norms, steps, stopped)

    def _minibatch_loss(self, mb: RolloutTensors, clip: float
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """L on the minibatch ``mb``, and (L, L^CLIP, L^VF, entropy, approx_kl,
        clip_fraction) (6,) without a graph."""
        s, value = self.s, self.value
        assert value is not None
        log_prob, entropy = self.policy.log_prob_entropy(mb.obs, mb.actions)
        log_ratio = log_prob - mb.old_log_prob
        ratio = log_ratio.exp()
        mb_advantages = normalize(mb.advantages) if s.normalize_advantage else mb.advantages
        pg_loss = clipped_surrogate(ratio, mb_advantages, clip)
        value_loss = clipped_value_loss(value(mb.obs), mb.old_values, mb.returns,
                                        s.clip_range_vf)
        entropy = entropy.mean()
        loss = self.loss(pg_loss, value_loss, entropy)
        with torch.no_grad():
            approx_kl = ((ratio - 1.0) - log_ratio).mean()
            clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
            terms = torch.stack([loss, pg_loss, value_loss, entropy, approx_kl, clip_fraction])
        return loss, terms
