"""The one on-policy path: what REINFORCE, A2C and PPO share, written once.

An algorithm holds a policy pi_theta, an optional critic V_phi, one Adam optimizer over both
(a learning rate per network), gradient clipping and learning-rate annealing; it collects
batches in its declared mode and learns from them in its own way:

    collection "episodes"  whole episodes from a fresh reset, episodes_per_update per batch
                           (REINFORCE; the budget counts episodes)
    collection "steps"     n_steps x num_envs transitions, episodes carried across batches
                           (A2C, PPO; the budget counts env steps)

    advantages  A_t by GAE(gamma, lambda) (``rlfoundations.advantages.gae``) with V from the
                critic, or V = 0 without one; lambda = 1 and V = 0 give the lesson's G_t
    learn       the algorithm's loss and how many gradient steps it takes on a batch

So ``reinforce.py``, ``a2c.py`` and ``ppo.py`` differ only in ``learn``. The trainer
(``rlfoundations.trainer``) drives any object of the ``Algorithm`` protocol below.
"""

from __future__ import annotations

from typing import (
    Any,
    ClassVar,
    Generic,
    Literal,
    Protocol,
    TypeVar,
    get_args,
    get_origin,
    runtime_checkable,
)

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlfoundations.advantages import gae
from rlfoundations.checkpoint import load_state_tensors, state_tensors
from rlfoundations.nn import Actor, Policy, make_actor, orthogonal_init, policy_for, value_for
from rlfoundations.normalization import ObservationNormalizer, RewardScaler
from rlfoundations.rollout import Batch, Collector, concat_envs
from rlfoundations.settings import (
    ActorCriticSettings,
    OnPolicySettings,
    ReinforceSettings,
    TrainSettings,
)
from rlfoundations.threads import ThreadChooser, learning

SettingsT = TypeVar("SettingsT", bound=OnPolicySettings)


@runtime_checkable
class Algorithm(Protocol):
    """What the trainer needs of an algorithm."""

    name: ClassVar[str]
    settings_type: ClassVar[type[TrainSettings]]
    """The settings class it is built from (``settings.ALGORITHM_SETTINGS[name]``)."""
    metrics: ClassVar[tuple[str, ...]]
    """The names of the numbers ``update`` returns (columns of progress.csv)."""
    policy: Policy
    actor: Actor
    obs_normalizer: ObservationNormalizer | None
    """The running observation statistics the policy acts on (also ``policy.obs_normalizer``),
    or None: model.safetensors stores them as "obs_norm.*"."""
    collect_transform: Any
    """What the collector applies to observations before the actor sees them and the batch
    keeps them (the on-policy path: the normalizer, which moves its statistics; the
    off-policy one: None, its buffer keeps raw observations)."""
    env_steps: int
    """Env transitions collected so far (autoreset steps excluded)."""
    episodes: int
    """Episodes finished so far."""
    threads: ThreadChooser | None
    """The trainer's thread chooser: the algorithm times its learning with it."""

    def collect(self, collector: Collector) -> Batch:
        """The next batch, in the algorithm's collection mode."""
        ...

    def update(self, batch: Batch) -> dict[str, float]:
        """Learn from ``batch``; the metrics named in ``metrics``."""
        ...

    def finished(self) -> bool:
        """Whether the budget is spent."""
        ...

    def budget(self) -> tuple[str, int, int]:
        """(unit, used, total): "episodes" or "env_steps", for progress bars."""
        ...

    def modules(self) -> dict[str, nn.Module]:
        """The networks to save, by name ("policy", "value")."""
        ...

    def state_for_checkpoint(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Everything the algorithm needs to continue: (tensors, JSON-able state)."""
        ...

    def load_checkpoint(self, tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
        """Restore what ``state_for_checkpoint`` returned."""
        ...


def settings_from_parameter(cls: type, generic: type) -> None:
    """``settings_type`` is the class's parameter: ``A2C(OnPolicyAlgorithm[A2CSettings])``
    has A2CSettings (written once, where the type checker reads it too)."""
    for base in cls.__dict__.get("__orig_bases__", ()):
        if get_origin(base) is generic:
            cls.settings_type = get_args(base)[0]  # type: ignore[attr-defined]


def adam(groups: list[dict[str, Any]], eps: float = 1e-8) -> torch.optim.Adam:
    """Adam, fused where this torch build offers it on the CPU (cheaper a step: one kernel)."""
    try:
        return torch.optim.Adam(groups, eps=eps, fused=True)
    except (RuntimeError, TypeError):  # pragma: no cover - older torch builds
        return torch.optim.Adam(groups, eps=eps, foreach=True)


def grad_norm(params: list[nn.Parameter], max_norm: float | None) -> float:
    """The global L2 norm of the gradients (before clipping), clipped to ``max_norm`` if set."""
    if max_norm is not None:
        return float(torch.nn.utils.clip_grad_norm_(params, max_norm))
    grads = [p.grad for p in params if p.grad is not None]
    return float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0


def flat(batch: Batch, *arrays: np.ndarray) -> list[torch.Tensor]:
    """obs, actions and any (T, N) arrays at the valid steps, as torch tensors (M, ...)."""
    valid = batch.valid
    return [torch.from_numpy(np.ascontiguousarray(batch.obs[:-1][valid])),
            torch.from_numpy(np.ascontiguousarray(batch.actions[valid])),
            *flat_arrays(batch, *arrays)]


def flat_arrays(batch: Batch, *arrays: np.ndarray) -> list[torch.Tensor]:
    """(T, N) arrays at the valid steps, as float32 torch tensors (M,)."""
    return [torch.from_numpy(np.ascontiguousarray(a[batch.valid], dtype=np.float32))
            for a in arrays]


def explained_variance(values: np.ndarray, returns: np.ndarray) -> float:
    """1 - Var(R - V) / Var(R): how much of the returns' variance the critic explains (1 is
    perfect, 0 is no better than a constant, below 0 worse); NaN when Var(R) = 0."""
    var = float(np.var(returns))
    return float("nan") if var == 0.0 else 1.0 - float(np.var(returns - values)) / var


@torch.no_grad()
def values_of(value: nn.Module, obs: np.ndarray) -> np.ndarray:
    """V(s) for obs of shape (T+1, N, obs_dim) -> (T+1, N), float64."""
    shape = obs.shape[:-1]
    v = value(torch.from_numpy(obs.reshape(-1, obs.shape[-1])))
    return v.numpy().astype(np.float64).reshape(shape)


class OnPolicyAlgorithm(Generic[SettingsT]):
    """Policy pi_theta, optional critic V_phi, their optimizer, and the collection mode."""

    name: ClassVar[str]
    settings_type: ClassVar[type[TrainSettings]]
    collection: ClassVar[Literal["episodes", "steps"]]
    metrics: ClassVar[tuple[str, ...]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        settings_from_parameter(cls, OnPolicyAlgorithm)

    def __init__(self, s: SettingsT, observation_space: gym.Space, action_space: gym.Space,
                 rng: np.random.Generator):
        self.s = s
        self.policy = policy_for(s, observation_space, action_space)
        shared_trunk = isinstance(s, ActorCriticSettings) and s.shared_trunk
        self.value = (value_for(self.policy, self.policy.obs_dim, s.vf_hidden,
                                s.activation, shared_trunk)
                      if self.uses_critic() else None)
        if s.ortho_init:
            orthogonal_init(self.policy, self.value)
        policy_params = list(self.policy.parameters())
        seen = {id(p) for p in policy_params}
        value_params = [p for p in (self.value.parameters() if self.value else [])
                        if id(p) not in seen]  # a shared trunk belongs to the policy group
        self.params = policy_params + value_params
        groups = [{"params": policy_params, "lr": s.lr, "initial_lr": s.lr}]
        if value_params:
            vf_lr = s.lr if s.vf_lr is None else s.vf_lr
            groups.append({"params": value_params, "lr": vf_lr, "initial_lr": vf_lr})
        self.optimizer = adam(groups, s.adam_eps)
        self.actor = make_actor(self.policy, rng, action_space)
        self.obs_normalizer: ObservationNormalizer | None = None
        self.reward_scaler: RewardScaler | None = None
        if s.normalize_obs:  # the policy carries it: evaluation and saved runs use it too
            self.obs_normalizer = ObservationNormalizer(self.policy.obs_dim, s.clip_obs)
            self.policy.obs_normalizer = self.obs_normalizer
        if s.normalize_reward:
            self.reward_scaler = RewardScaler(s.num_envs, s.gamma, s.clip_reward)
        # Minibatch shuffling (fixed-length rollouts): drawn first from rng, before any action
        # noise, so a seed gives the same run as before this base class existed.
        self.generator = (torch.Generator().manual_seed(int(rng.integers(2**62)))
                          if self.collection == "steps" else None)
        self.env_steps = 0
        self.episodes = 0
        self._used_before_batch = 0
        self.threads: ThreadChooser | None = None

    # ------------------------------------------------------------ declared by subclasses
    def uses_critic(self) -> bool:
        """Whether the algorithm learns V_phi (A2C, PPO; REINFORCE with a value baseline)."""
        return True

    def learn(self, batch: Batch, budget_left: float) -> dict[str, float]:
        """The algorithm's loss and gradient steps on ``batch``; its metrics."""
        raise NotImplementedError

    # ---------------------------------------------------------------------- the path
    @property
    def collect_transform(self) -> ObservationNormalizer | None:
        """The collector normalizes (and moves the statistics): batches hold what the
        policy saw."""
        return self.obs_normalizer

    def modules(self) -> dict[str, nn.Module]:
        return {"policy": self.policy} | ({"value": self.value} if self.value else {})

    def budget(self) -> tuple[str, int, int]:
        unit = self.s.budget_unit
        return unit, self.episodes if unit == "episodes" else self.env_steps, self.s.budget

    def finished(self) -> bool:
        _, used, total = self.budget()
        return used >= total

    def collect(self, collector: Collector) -> Batch:
        self._used_before_batch = self.budget()[1]
        if self.collection == "episodes":
            s = self.s
            assert isinstance(s, ReinforceSettings)
            rounds = s.episodes_per_update // s.num_envs
            batches = [collector.episodes() for _ in range(rounds)]
            batch = batches[0] if rounds == 1 else concat_envs(batches)
        else:
            assert isinstance(self.s, ActorCriticSettings)
            batch = collector.steps(self.s.n_steps)
        self.env_steps += batch.num_steps
        self.episodes += len(batch.episode_returns)
        return batch

    def update(self, batch: Batch) -> dict[str, float]:
        """Anneal the learning rates to the budget left before this batch, then learn."""
        left = max(0.0, 1.0 - self._used_before_batch / self.s.budget)
        factor = left if self.s.anneal_lr else 1.0
        for group in self.optimizer.param_groups:
            group["lr"] = group["initial_lr"] * factor
        with learning(self.threads):
            metrics = self.learn(batch, left)
        return metrics | {"lr": self.s.lr * factor}

    def scaled_rewards(self, batch: Batch) -> np.ndarray:
        """The rewards the advantages are computed on, (T, N): r / std(discounted return)
        step by step with reward scaling (its running statistics move once per call), else
        r times reward_scale."""
        if self.reward_scaler is not None:
            done = batch.terminated | batch.truncated
            return self.reward_scaler.scale_rollout(batch.rewards, done, batch.valid)
        return batch.rewards * self.s.reward_scale

    def advantages(self, batch: Batch, gae_lambda: float, rewards: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A_t, returns A_t + V(s_t), V(s_t)), each (T, N), by GAE(gamma, ``gae_lambda``) on
        ``rewards`` (default: :meth:`scaled_rewards`) with the critic as it is now; V = 0
        without a critic, so lambda = 1 gives G_t."""
        if self.value is None:
            v = np.zeros(batch.obs.shape[:2])
        else:
            v = values_of(self.value, batch.obs)
        if rewards is None:
            rewards = self.scaled_rewards(batch)
        advantages, returns = gae(rewards, v[:-1], v[1:], batch.terminated, batch.truncated,
                                  self.s.gamma, gae_lambda, batch.valid)
        return advantages, returns, v[:-1]

    def loss(self, pg_loss: torch.Tensor, value_loss: torch.Tensor | None,
             entropy: torch.Tensor) -> torch.Tensor:
        """L = L^PG + vf_coef L^VF - ent_coef H (terms that are off are left out)."""
        loss = pg_loss
        if value_loss is not None:
            loss = loss + self.s.vf_coef * value_loss
        if self.s.ent_coef:
            loss = loss - self.s.ent_coef * entropy
        return loss

    # ------------------------------------------------------------------ checkpoints
    def state_for_checkpoint(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """(tensors, JSON-able state): networks, optimizer, shuffler, counters, actor."""
        tensors = state_tensors({**self.modules(), **self._normalizers()})
        opt = self.optimizer.state_dict()
        for idx, per_param in opt["state"].items():
            for key, value in per_param.items():
                tensors[f"optim.{idx}.{key}"] = torch.as_tensor(value)
        if self.generator is not None:
            tensors["rng.minibatch"] = self.generator.get_state()
        actor_state, block = self.actor.rng_state()
        if block is not None:
            tensors["actor.noise_block"] = torch.from_numpy(block)
        groups = [{k: list(v) if isinstance(v, tuple) else v for k, v in g.items()}
                  for g in opt["param_groups"]]
        state = {"optimizer_groups": groups, "env_steps": self.env_steps,
                 "episodes": self.episodes, "used_before_batch": self._used_before_batch,
                 "actor": actor_state}
        return tensors, state

    def load_checkpoint(self, tensors: dict[str, torch.Tensor], state: dict[str, Any]) -> None:
        """Restore what :meth:`state_for_checkpoint` captured."""
        load_state_tensors(self.modules(), tensors)
        per_param: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, idx, name = key.split(".", 2)
                per_param.setdefault(int(idx), {})[name] = value
        groups = [{k: tuple(v) if k == "betas" else v for k, v in g.items()}
                  for g in state["optimizer_groups"]]
        self.optimizer.load_state_dict({"state": per_param, "param_groups": groups})
        if self.generator is not None:
            self.generator.set_state(tensors["rng.minibatch"])
        load_state_tensors(self._normalizers(), tensors)
        if self.reward_scaler is not None:  # the envs restart from a reset: so do the
            self.reward_scaler.returns[:] = 0.0  # running discounted returns
        block = tensors.get("actor.noise_block")
        self.actor.set_rng_state(state["actor"], None if block is None else block.numpy())
        self.env_steps, self.episodes = int(state["env_steps"]), int(state["episodes"])
        self._used_before_batch = int(state["used_before_batch"])

    def _normalizers(self) -> dict[str, ObservationNormalizer | RewardScaler | None]:
        return {"obs_norm": self.obs_normalizer, "reward_norm": self.reward_scaler}

    def step(self, loss: torch.Tensor) -> float:
        """One optimizer step on ``loss``; the gradient norm before clipping."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = grad_norm(self.params, self.s.max_grad_norm)
        self.optimizer.step()
        return norm
