"""The networks of the off-policy family: Q-functions learned from replayed transitions, and
the actors that act on them.

* ``TwinQ``: K critics Q_k(s, a) of one shape (SAC and TD3 take K = 2, the clipped double-Q
  target min_k Q_k). Their weights are stacked, (K, in, out) a layer, so all K run as one
  batched matrix product (``forward``); ``forward_reference`` runs them one by one from the
  same parameters, the plain path a test compares with.
* ``SquashedGaussianPolicy`` (SAC): a = tanh(u), u ~ N(mu_theta(s), sigma_theta(s)^2).
* ``DeterministicPolicy`` (TD3): a = mu_theta(s) = tanh(f_theta(s)).
* DQN's Q(s, .) is ``nn.CategoricalPolicy`` itself: its logits are Q(s, a) for every a, so
  its deterministic action is the lesson's greedy policy argmax_a Q(s, a), and its sample is
  softmax(Q(s, .)/tau) at tau = 1; ``EpsilonGreedyActor`` explores around the greedy action.

Actions: the actors and critics work in the unit box [-1, 1]^d; the env receives
``low + (a + 1) (high - low) / 2``. Acting runs the MLPs in numpy on views of the torch
parameters (as ``nn.NumpyActor``, for the same reason: a forward of one row costs torch
several times numpy's), or in torch under ``RLF_REFERENCE``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rlfoundations.nn import ACTIVATIONS, LOG_2PI, CategoricalPolicy, mlp
from rlfoundations.normalization import ObservationNormalizer
from rlfoundations.reference import forced
from rlfoundations.settings import LOG_STD_MAX, LOG_STD_MIN  # SB3's bounds on log sigma


class TwinQ(nn.Module):
    """Q_k(s, a) for k = 1..K, each an MLP on [s, a]: obs (B, obs_dim), actions (B, act_dim)
    -> (K, B). Weights ``w{i}`` (K, in, out) and biases ``b{i}`` (K, 1, out), initialized as
    ``nn.Linear`` initializes each critic's layer (uniform in +-1/sqrt(in))."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int],
                 activation: str = "relu", k: int = 2):
        super().__init__()
        self.k, self.activation = int(k), activation
        self.act = ACTIVATIONS[activation]()
        sizes = [int(obs_dim) + int(act_dim), *hidden, 1]
        self.n_layers = len(sizes) - 1
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            bound = 1.0 / math.sqrt(n_in)
            self.register_parameter(f"w{i}", nn.Parameter(
                torch.empty(self.k, n_in, n_out).uniform_(-bound, bound)))
            self.register_parameter(f"b{i}", nn.Parameter(
                torch.empty(self.k, 1, n_out).uniform_(-bound, bound)))

    def layers(self, detach: bool = False, first: int | None = None
               ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight, bias) of each layer, stacked over the critics (only the ``first`` ones
        if given), detached with ``detach``."""
        ws = [(getattr(self, f"w{i}"), getattr(self, f"b{i}")) for i in range(self.n_layers)]
        if first is not None:
            ws = [(w[:first], b[:first]) for w, b in ws]
        return [(w.detach(), b.detach()) for w, b in ws] if detach else ws

    def forward(self, obs: torch.Tensor, actions: torch.Tensor,
                detach_params: bool = False, first: int | None = None) -> torch.Tensor:
        """All K critics (or the ``first`` ones) as batched matrix products, (K, B).
        ``detach_params``: no gradient reaches the critics' parameters (the actor's loss
        needs dQ/da only)."""
        x = torch.cat([obs, actions], -1)
        layers = self.layers(detach_params, first)
        h = x.unsqueeze(0).expand(layers[0][0].shape[0], *x.shape)
        for i, (w, b) in enumerate(layers):
            h = torch.baddbmm(b, h, w)
            if i < self.n_layers - 1:
                h = self.act(h)
        return h.squeeze(-1)

    def forward_reference(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The same K critics one at a time, layer by layer with F.linear: (K, B)."""
        x = torch.cat([obs, actions], -1)
        out = []
        for k in range(self.k):
            h = x
            for i, (w, b) in enumerate(self.layers()):
                h = F.linear(h, w[k].T, b[k, 0])
                if i < self.n_layers - 1:
                    h = self.act(h)
            out.append(h.squeeze(-1))
        return torch.stack(out)


def unit_box(action_space: gym.Space) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of a bounded Box, float32: what a = -1 and a = +1 map to."""
    if not (isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1):
        raise TypeError(f"SAC and TD3 need a flat Box action space, got {action_space}; for "
                        "Discrete actions, train dqn")
    low, high = action_space.low.astype(np.float32), action_space.high.astype(np.float32)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(f"the action space {action_space} is unbounded: SAC and TD3 squash "
                         "their actions into the Box, which needs finite bounds")
    return low, high


class _BoxPolicy(nn.Module):
    """What the off-policy actors share: their sizes and the Box their unit actions map to."""

    discrete = False
    obs_normalizer: ObservationNormalizer | None = None

    def __init__(self, obs_dim: int, act_dim: int, activation: str, low: np.ndarray,
                 high: np.ndarray):
        super().__init__()
        self.obs_dim, self.act_dim, self.activation = int(obs_dim), int(act_dim), activation
        self.low, self.high = low, high


class SquashedGaussianPolicy(_BoxPolicy):
    """SAC's actor: u ~ N(mu_theta(s), diag(sigma_theta(s))^2), a = tanh(u) in [-1, 1]^d.

    By the change of variables a = tanh(u), da_j/du_j = 1 - tanh(u_j)^2, so

        log pi(a|s) = sum_j [ log N(u_j; mu_j, sigma_j) - log(1 - tanh(u_j)^2) ]

    with log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), the form that stays finite
    where tanh(u) rounds to +-1. The trunk is an MLP with the activation after every hidden
    layer; one head gives mu and log sigma (clipped to [LOG_STD_MIN, LOG_STD_MAX]).
    Deterministic action: tanh(mu)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int],
                 activation: str, low: np.ndarray, high: np.ndarray):
        super().__init__(obs_dim, act_dim, activation, low, high)
        self.trunk = nn.Sequential(*mlp([self.obs_dim, *hidden], activation),
                                   ACTIVATIONS[activation]())
        self.head = nn.Linear(int(hidden[-1]), 2 * self.act_dim)

    def mean_log_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.head(self.trunk(obs)).chunk(2, -1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(mu_theta(s)), (B, act_dim)."""
        return torch.tanh(self.mean_log_std(obs)[0])

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """a ~ pi(.|s) by the reparameterization u = mu + sigma * eps, eps ~ N(0, 1) (the
        gradient flows through a), and log pi(a|s): (B, act_dim), (B,)."""
        mean, log_std = self.mean_log_std(obs)
        eps = torch.randn_like(mean)
        u = mean + log_std.exp() * eps
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * LOG_2PI
                    - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_prob

    def actor(self, rng: np.random.Generator, action_space: gym.Space | None = None):
        return SquashedActor(self, rng)


class DeterministicPolicy(_BoxPolicy):
    """TD3's actor: mu_theta(s) = tanh(f_theta(s)) in [-1, 1]^d."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int],
                 activation: str, low: np.ndarray, high: np.ndarray):
        super().__init__(obs_dim, act_dim, activation, low, high)
        self.net = mlp([self.obs_dim, *hidden, self.act_dim], activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))

    def actor(self, rng: np.random.Generator, action_space: gym.Space | None = None):
        return NoisyActor(self, rng)


def numpy_layers(modules: Sequence[nn.Module]) -> list[tuple[np.ndarray, np.ndarray] | str]:
    """The Linear layers and activations of ``modules`` as numpy views (W^T, b) and names;
    TypeError for any other layer (nothing is skipped silently)."""
    out: list[tuple[np.ndarray, np.ndarray] | str] = []
    for m in modules:
        if type(m) is nn.Linear:
            out.append((m.weight.detach().numpy().T, m.bias.detach().numpy()))
        elif type(m) in (nn.ReLU, nn.Tanh):
            out.append("relu" if type(m) is nn.ReLU else "tanh")
        else:
            raise TypeError(f"no numpy forward for layer {type(m).__name__}")
    return out


def run_numpy(layers: list, x: np.ndarray) -> np.ndarray:
    for layer in layers:
        if isinstance(layer, str):
            x = np.maximum(x, 0.0, out=x) if layer == "relu" else np.tanh(x, out=x)
        else:
            x = x @ layer[0] + layer[1]
    return x


class OffPolicyActor:
    """Acts for an off-policy learner: ``act(obs)`` -> (a in the unit box to store, the
    env's action). ``random``: uniform actions (the warm-up before learning starts).
    ``normalizer``: observations pass through it first (its statistics move while it
    trains), for a collector that hands over raw observations."""

    def __init__(self, policy: Any, rng: np.random.Generator):
        self.policy, self.rng = policy, rng
        self.random = False
        self.normalizer: ObservationNormalizer | None = None
        self.numpy = None if forced() else self._numpy_layers()

    def _numpy_layers(self) -> list | None:
        return None

    def rng_state(self) -> tuple[dict, np.ndarray | None]:
        return {"rng": self.rng.bit_generator.state, "k": 0}, None

    def set_rng_state(self, state: dict, block: np.ndarray | None) -> None:
        self.rng.bit_generator.state = state["rng"]

    def _seen(self, obs: np.ndarray) -> np.ndarray:
        return obs if self.normalizer is None else self.normalizer(obs)


class _BoxActor(OffPolicyActor):
    def __init__(self, policy, rng: np.random.Generator):
        super().__init__(policy, rng)
        self.low, self.high = policy.low, policy.high
        self.half = (self.high - self.low) / 2.0

    def to_env(self, a: np.ndarray) -> np.ndarray:
        """a in [-1, 1]^d -> low + (a + 1) (high - low) / 2."""
        return (self.low + (a + 1.0) * self.half).astype(np.float32)

    def act(self, obs: np.ndarray, deterministic: bool = False
            ) -> tuple[np.ndarray, np.ndarray]:
        obs = self._seen(obs)
        if self.random and not deterministic:
            a = self.rng.uniform(-1.0, 1.0, (len(obs), len(self.low))).astype(np.float32)
        else:
            a = self.unit_action(obs, deterministic)
        return a, self.to_env(a)

    def unit_action(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        raise NotImplementedError


class SquashedActor(_BoxActor):
    """SAC acting: tanh(mu) deterministic, tanh(mu + sigma eps) sampled."""

    def _numpy_layers(self) -> list | None:
        return numpy_layers([*self.policy.trunk, self.policy.head])

    def unit_action(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        if self.numpy is None:
            with torch.no_grad():
                mean_t, log_std_t = self.policy.mean_log_std(torch.as_tensor(obs))
            mean, log_std = mean_t.numpy(), log_std_t.numpy()
        else:
            mean, log_std = np.split(run_numpy(self.numpy, obs.astype(np.float32)), 2, -1)
            log_std = np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        if deterministic:
            return np.tanh(mean)
        noise = self.rng.standard_normal(mean.shape).astype(np.float32)
        return np.tanh(mean + np.exp(log_std) * noise).astype(np.float32)


class NoisyActor(_BoxActor):
    """TD3 acting: mu(s), plus N(0, sigma^2) exploration noise clipped to the box."""

    sigma = 0.1

    def _numpy_layers(self) -> list | None:
        return numpy_layers(list(self.policy.net))

    def unit_action(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        if self.numpy is None:
            with torch.no_grad():
                mu = self.policy(torch.as_tensor(obs)).numpy()
        else:
            mu = np.tanh(run_numpy(self.numpy, obs.astype(np.float32)))
        if deterministic or self.sigma == 0.0:
            return mu.astype(np.float32)
        noise = self.sigma * self.rng.standard_normal(mu.shape)
        return np.clip(mu + noise, -1.0, 1.0).astype(np.float32)


class EpsilonGreedyActor(OffPolicyActor):
    """DQN acting: with probability epsilon a uniformly random action, else the greedy
    argmax_a Q(s, a); ``random``: always random (the warm-up)."""

    def __init__(self, q: CategoricalPolicy, rng: np.random.Generator):
        super().__init__(q, rng)
        self.n_actions = q.n_actions
        self.epsilon = 1.0

    def _numpy_layers(self) -> list | None:
        return numpy_layers(list(self.policy.net))

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        if self.numpy is None:
            with torch.no_grad():
                return self.policy(torch.as_tensor(obs)).numpy()
        return run_numpy(self.numpy, obs.astype(np.float32))

    def act(self, obs: np.ndarray, deterministic: bool = False
            ) -> tuple[np.ndarray, np.ndarray]:
        obs = self._seen(obs)
        greedy = self.q_values(obs).argmax(-1)
        if deterministic:
            return greedy, greedy
        eps = 1.0 if self.random else self.epsilon
        explore = self.rng.random(len(obs)) < eps
        random = self.rng.integers(0, self.n_actions, len(obs))
        a = np.where(explore, random, greedy).astype(np.int64)
        return a, a


DEFAULT_HIDDEN = {"dqn": (64, 64), "sac": (256, 256), "td3": (400, 300)}
"""Hidden sizes by algorithm when the settings give none (Stable-Baselines3's)."""


def policy_hidden(algo: str, hidden: Sequence[int] | None) -> tuple[int, ...]:
    return DEFAULT_HIDDEN[algo] if hidden is None else tuple(int(h) for h in hidden)


def offpolicy_policy(algo: str, hidden: Sequence[int] | None, activation: str,
                     observation_space: gym.Space, action_space: gym.Space) -> nn.Module:
    """The acting network of a saved ``algo`` run, as its settings describe it."""
    obs_dim = int(observation_space.shape[0])  # type: ignore[index]
    sizes = policy_hidden(algo, hidden)
    if algo == "dqn":
        assert isinstance(action_space, gym.spaces.Discrete)
        return CategoricalPolicy(obs_dim, int(action_space.n), sizes, activation)
    low, high = unit_box(action_space)
    cls = SquashedGaussianPolicy if algo == "sac" else DeterministicPolicy
    return cls(obs_dim, len(low), sizes, activation, low, high)
