"""The one off-policy path: what DQN, SAC and TD3 share, written once.

The lesson's Q(s, a) is learned from transitions that any earlier policy collected: they go
into a replay buffer (``rlfoundations.replay``), and minibatches drawn from it make the
Bellman backup a regression target,

    y = R + discount * (1 - terminated) * V'(s'),      L(phi) = E[(Q_phi(s, a) - y)^2]

with V' from *target* networks that follow the learned ones slowly (Polyak averaging,
theta' <- tau theta + (1 - tau) theta'), so the target does not move with every step.

The trainer (``rlfoundations.trainer``) drives this class as it drives the on-policy one:
``collect`` then ``update``. Here one trainer batch is ``steps_per_batch`` env steps, inside
which collection and learning interleave as the algorithm declares:

    learning_starts   env steps of uniformly random actions before the first gradient step
    train_freq        env steps (per env) between rounds of learning
    gradient_steps    gradient steps in each round, each on a fresh minibatch
    tau, target_update_interval   how the target networks follow

``update`` then returns the batch's averaged metrics, one progress row. Subclasses provide
the networks (``build``), the behaviour (``actor``) and one gradient step (``learn_step``);
``dqn.py``, ``sac.py`` and ``td3.py`` differ only there.
"""

from __future__ import annotations

import copy
import math
from typing import Any, ClassVar, Generic, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlfoundations import reference
from rlfoundations.algos.base import adam, grad_norm, settings_from_parameter
from rlfoundations.checkpoint import load_state_tensors, state_tensors
from rlfoundations.memory import check_fits
from rlfoundations.normalization import ObservationNormalizer
from rlfoundations.qnets import OffPolicyActor
from rlfoundations.replay import ReplayBuffer, buffer_bytes
from rlfoundations.rollout import Batch, Collector, concat_time
from rlfoundations.settings import OffPolicySettings, TrainSettings
from rlfoundations.threads import ThreadChooser, learning

SettingsT = TypeVar("SettingsT", bound=OffPolicySettings)


@torch.no_grad()
def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta', every parameter (tau = 1: a copy)."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        if tau == 1.0:
            t.copy_(s)
        else:
            t.lerp_(s, tau)


ModuleT = TypeVar("ModuleT", bound=nn.Module)


def frozen_copy(module: ModuleT) -> ModuleT:
    """A target network: a copy of ``module`` that no optimizer moves."""
    target = copy.deepcopy(module)
    target.requires_grad_(False)
    return target


class OffPolicyAlgorithm(Generic[SettingsT]):
    """Replay buffer, target networks, the interleaving of acting and learning."""

    name: ClassVar[str]
    settings_type: ClassVar[type[TrainSettings]]
    metrics: ClassVar[tuple[str, ...]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        settings_from_parameter(cls, OffPolicyAlgorithm)

    def __init__(self, s: SettingsT, observation_space: gym.Space, action_space: gym.Space,
                 rng: np.random.Generator):
        self.s = s
        if not (isinstance(observation_space, gym.spaces.Box)
                and len(observation_space.shape) == 1):
            raise TypeError(f"observations must be a flat Box, got {observation_space}")
        self.obs_dim = int(observation_space.shape[0])
        self.learn_rng = np.random.default_rng(int(rng.integers(2**62)))  # minibatches
        self.fast_step: Any = None
        """The hand-written gradient step (``offpolicy_fast``), made at its first step; its
        metrics are summed in a tensor and read by ``update``."""
        self.build(observation_space, action_space)
        self.optimizers: dict[str, torch.optim.Optimizer] = self.make_optimizers()
        discrete = isinstance(action_space, gym.spaces.Discrete)
        size = int(np.prod(action_space.shape or ()))
        action_shape: tuple[int, ...] = () if discrete else (size,)
        action_dtype = np.int64 if discrete else np.float32
        check_fits(f"a replay buffer of {s.buffer_size:,} transitions",
                   buffer_bytes(s.buffer_size, self.obs_dim, action_shape, action_dtype),
                   "make buffer_size smaller")
        self.buffer = ReplayBuffer(s.buffer_size, self.obs_dim, action_shape, action_dtype,
                                   s.num_envs, s.gamma, s.n_step)
        self.obs_normalizer: ObservationNormalizer | None = None
        self.actor: OffPolicyActor = self.make_actor(rng)
        if s.normalize_obs:  # the policy carries it for evaluation; the actor moves it
            self.obs_normalizer = ObservationNormalizer(self.obs_dim, s.clip_obs)
            self.policy.obs_normalizer = self.obs_normalizer
            self.actor.normalizer = self.obs_normalizer
        self.env_steps = 0
        self.episodes = 0
        self.grad_steps = 0
        self.threads: ThreadChooser | None = None  # the trainer's, which times each round
        self._sums: dict[str, float] = {}
        self._count = 0

    # ------------------------------------------------------------ declared by subclasses
    policy: Any
    """The network that acts (saved as "policy"; evaluation and ``rlf eval`` use it)."""

    def build(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        """Make the networks and their targets."""
        raise NotImplementedError

    def make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        raise NotImplementedError

    def make_actor(self, rng: np.random.Generator) -> OffPolicyActor:
        raise NotImplementedError

    def learn_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """One gradient step on a minibatch; its metrics."""
        raise NotImplementedError

    def reference_step(self, data: dict[str, torch.Tensor]) -> dict[str, float]:
        """The autograd step (where the algorithm also has a hand-written one)."""
        raise NotImplementedError

    fast_refused: str | None = "no hand-written step"
    """Why the hand-written step cannot take this run (None: it can; SAC and TD3 say)."""

    def fast(self) -> bool:
        """Whether gradient steps take the hand-written path: asked for (``fast_update``),
        possible (``fast_refused``) and not overridden by the library's reference switch."""
        return (self.s.fast_update and self.fast_refused is None
                and not reference.forced())

    def fast_or_reference_step(self, data: dict[str, torch.Tensor], step_type: Any,
                               flag: bool) -> dict[str, float]:
        """One gradient step: by ``step_type(self)`` (made at the first; ``flag`` its
        step's due-flag; metrics summed in its tensor) where ``fast()``, else
        ``reference_step``, with Adam's state handed over between the two."""
        if self.fast():
            if self.fast_step is None:
                self.fast_step = step_type(self)
            self.fast_step.step(data, flag)
            return {}
        self.leave_fast_path()
        return self.reference_step(data)

    def targets(self) -> dict[str, nn.Module]:
        """The target networks, by name (saved in checkpoints only)."""
        return {}

    def before_steps(self) -> None:
        """Called before each round of env steps (DQN sets epsilon here)."""

    # ---------------------------------------------------------------------- the path
    @property
    def collect_transform(self) -> None:
        """The collector hands over raw observations: the buffer keeps them raw and the
        actor normalizes what it acts on."""
        return None

    def modules(self) -> dict[str, nn.Module]:
        raise NotImplementedError

    def budget(self) -> tuple[str, int, int]:
        return "env_steps", self.env_steps, self.s.total_timesteps

    def finished(self) -> bool:
        return self.env_steps >= self.s.total_timesteps

    def learning(self) -> bool:
        """Whether gradient steps are due: after more than learning_starts env steps (the
        first learning_starts act uniformly at random), as Stable-Baselines3 counts."""
        return self.env_steps > self.s.learning_starts

    def collect(self, collector: Collector) -> Batch:
        """``steps_per_batch`` env steps (fewer at the end of the budget), with a round of
        ``gradient_steps`` after every ``train_freq`` once learning has started."""
        s, batches, start = self.s, [], self.env_steps
        self._sums, self._count = {}, 0
        if self.fast_step is not None:
            self.fast_step.metrics.reset()
        while self.env_steps - start < s.steps_per_batch and not self.finished():
            self.actor.random = self.env_steps < s.learning_starts
            self.before_steps()
            left = -(-(s.total_timesteps - self.env_steps) // s.num_envs)  # ceil
            batch = collector.steps(min(s.train_freq, left))
            self.buffer.add(batch)
            self.env_steps += batch.num_steps
            self.episodes += len(batch.episode_returns)
            batches.append(batch)
            if batch.num_steps and self.learning():  # not after an autoreset step alone
                with learning(self.threads):
                    for _ in range(s.gradient_steps):
                        self._add(self.learn_step(self.sample()))
                        self.grad_steps += 1
        return concat_time(batches)

    def sample(self) -> dict[str, torch.Tensor]:
        """A minibatch, observations normalized with the statistics of now (frozen)."""
        norm = self.obs_normalizer
        return self.buffer.sample(self.s.batch_size, self.learn_rng,
                                  None if norm is None else norm.normalize)

    def _add(self, metrics: dict[str, float]) -> None:
        for key, value in metrics.items():
            self._sums[key] = self._sums.get(key, 0.0) + value
        self._count += 1

    def update(self, batch: Batch) -> dict[str, float]:
        """The batch's learning was done as it was collected: its mean metrics (none
        before the first gradient step: their cells stay empty), the gradient steps so far
        and the learning rate."""
        if self.fast_step is not None:  # the fast path's sums, read once a batch
            for key, value in self.fast_step.metrics.take().items():
                self._sums[key] = self._sums.get(key, 0.0) + value
        means = {k: v / self._count for k, v in self._sums.items()} if self._count else {}
        return means | {"grad_steps": float(self.grad_steps), "lr": self.s.lr}

    def leave_fast_path(self) -> None:
        """Before a reference step: Adam's state goes back to the optimizers, so either path
        continues the other."""
        if self.fast_step is not None:
            self.fast_step.store_adam(self.optimizers)
            self.fast_step.forget_adam()

    def step(self, name: str, loss: torch.Tensor, params: list[nn.Parameter],
             norm: bool = False) -> float:
        """One step of optimizer ``name`` on ``loss``; the gradient norm before clipping
        (computed only with ``norm`` or max_grad_norm, else NaN: it costs a pass over the
        gradients)."""
        opt = self.optimizers[name]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        value = (grad_norm(params, self.s.max_grad_norm)
                 if norm or self.s.max_grad_norm is not None else math.nan)
        opt.step()
        return value

    def adam(self, params: list[nn.Parameter]) -> torch.optim.Optimizer:
        return adam([{"params": params, "lr": self.s.lr}], self.s.adam_eps)

    # ------------------------------------------------------------------ checkpoints
    def state_for_checkpoint(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Networks and targets, optimizers, the buffer, normalizer, RNGs and counters."""
        if self.fast_step is not None:  # the same checkpoint from either path
            self.fast_step.store_adam(self.optimizers)
        tensors = state_tensors({**self.modules(), **self.targets(),
                                 "obs_norm": self.obs_normalizer})
        groups = {}
        for name, opt in self.optimizers.items():
            state = opt.state_dict()
            for idx, per_param in state["state"].items():
                for key, value in per_param.items():
                    tensors[f"optim.{name}.{idx}.{key}"] = torch.as_tensor(value)
            groups[name] = [{k: list(v) if isinstance(v, tuple) else v for k, v in g.items()}
                            for g in state["param_groups"]]
        buffer_tensors, buffer_state = self.buffer.state()
        tensors |= buffer_tensors
        actor_state, _ = self.actor.rng_state()
        state = {"optimizer_groups": groups, "env_steps": self.env_steps,
                 "episodes": self.episodes, "grad_steps": self.grad_steps,
                 "actor": actor_state, "learn_rng": self.learn_rng.bit_generator.state,
                 "buffer": buffer_state, **self.extra_state()}
        return tensors, state

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass

    def load_checkpoint(self, tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
        load_state_tensors({**self.modules(), **self.targets()}, tensors)
        for name, opt in self.optimizers.items():
            prefix = f"optim.{name}."
            per_param: dict[int, dict[str, torch.Tensor]] = {}
            for key, value in tensors.items():
                if key.startswith(prefix):
                    idx, field = key[len(prefix):].split(".", 1)
                    per_param.setdefault(int(idx), {})[field] = value
            groups = [{k: tuple(v) if k == "betas" else v for k, v in g.items()}
                      for g in state["optimizer_groups"][name]]
            opt.load_state_dict({"state": per_param, "param_groups": groups})
        load_state_tensors({"obs_norm": self.obs_normalizer}, tensors)
        self.buffer.load(tensors, state["buffer"])
        self.actor.set_rng_state(state["actor"], None)
        self.learn_rng.bit_generator.state = state["learn_rng"]
        self.env_steps, self.episodes = int(state["env_steps"]), int(state["episodes"])
        self.grad_steps = int(state["grad_steps"])
        if self.fast_step is not None:  # Adam's state from the optimizers at the next step
            self.fast_step.forget_adam()
        self.load_extra_state(state)
