"""Policies and value networks (lesson 71.2, 71.5 and exercise 3).

* ``CategoricalPolicy``: pi_theta(a|s) = softmax(f_theta(s))_a for a Discrete action space;
  the lesson's network (64-64 ReLU MLP) by default.
* ``GaussianPolicy``: pi_theta(a|s) = N(a; mu_theta(s), diag(exp(log_std))^2) for a Box action
  space, with a state-independent learnable ``log_std`` initialised at 0 (exercise 3).
* ``ValueNetwork``: V_phi(s), the learned baseline / critic.

Acting is done in numpy by ``NumpyActor`` on *views* of the torch parameters (no copy: the
optimizer's in-place updates are seen at once). Why by hand: at batch size 1 a torch forward
costs about 30 us and ``torch.distributions`` sampling about 330 us, against about 5 us for
the same three matrix products in numpy; the gradient is still computed by torch, on the
whole batch at once, from the very same parameters, so the algorithm is unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import nn

LOG_2PI = math.log(2.0 * math.pi)
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


def mlp(sizes: Sequence[int], activation: str = "relu") -> nn.Sequential:
    """Linear layers of ``sizes`` with ``activation`` between them (none after the last)."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    if any(int(s) <= 0 for s in sizes):
        raise ValueError(f"layer sizes must be positive, got {list(sizes)}")
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class CategoricalPolicy(nn.Module):
    """pi_theta(a|s) = softmax(logits_theta(s))_a over ``n_actions`` discrete actions.

    Shapes: obs (B, obs_dim) -> logits (B, n_actions); actions (B,) int64.
    """

    discrete = True

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (64, 64),
                 activation: str = "relu"):
        super().__init__()
        self.obs_dim, self.n_actions = int(obs_dim), int(n_actions)
        self.net = mlp([self.obs_dim, *hidden, self.n_actions], activation)
        self.activation = activation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Categorical:
        return torch.distributions.Categorical(logits=self.net(obs), validate_args=False)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor):
        """log pi(a|s) and the entropy H[pi(.|s)], both (B,), computed directly from logits."""
        logp_all = torch.log_softmax(self.net(obs), dim=-1)
        log_prob = logp_all.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return log_prob, entropy


class GaussianPolicy(nn.Module):
    """pi_theta(a|s) = prod_j N(a_j; mu_theta(s)_j, sigma_j^2), sigma = exp(log_std).

    log pi(a|s) = sum_j [ -(a_j - mu_j)^2 / (2 sigma_j^2) - log sigma_j - log(2 pi) / 2 ]
    H[pi(.|s)]  = sum_j [ log sigma_j + (1 + log(2 pi)) / 2 ]

    ``log_std`` is a free parameter, independent of the state, initialised at 0 (sigma = 1),
    as in the lesson's exercise 3; the default mean network is its one hidden layer of 64.

    Clipping: the environment receives the sample clipped to the Box bounds, while the
    log-probability (and so the gradient) is that of the unclipped sample a ~ N(mu, sigma).
    This keeps log pi exact for the action the policy actually drew; the clip is treated as
    part of the environment (as Stable-Baselines3 and CleanRL do).

    Shapes: obs (B, obs_dim) -> mean (B, act_dim); actions (B, act_dim).
    """

    discrete = False

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (64,),
                 activation: str = "relu", log_std_init: float = 0.0):
        super().__init__()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.mean_net = mlp([self.obs_dim, *hidden, self.act_dim], activation)
        self.log_std = nn.Parameter(torch.full((self.act_dim,), float(log_std_init)))
        self.activation = activation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean_net(obs)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean_net(obs), self.log_std.exp(),
                                          validate_args=False)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor):
        """log pi(a|s) summed over action dimensions, and the entropy; both (B,)."""
        mean = self.mean_net(obs)
        z = (actions - mean) * torch.exp(-self.log_std)
        log_prob = (-0.5 * z.pow(2) - self.log_std - 0.5 * LOG_2PI).sum(-1)
        entropy = (self.log_std + 0.5 * (1.0 + LOG_2PI)).sum().expand(log_prob.shape)
        return log_prob, entropy


class ValueNetwork(nn.Module):
    """V_phi(s): obs (B, obs_dim) -> values (B,)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (64, 64), activation: str = "relu"):
        super().__init__()
        self.net = mlp([int(obs_dim), *hidden, 1], activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


Policy = CategoricalPolicy | GaussianPolicy


def make_policy(observation_space: gym.Space, action_space: gym.Space,
                hidden: Sequence[int] | None = None, activation: str = "relu",
                kind: str = "auto", log_std_init: float = 0.0) -> Policy:
    """The policy that fits ``action_space``: Categorical for Discrete, Gaussian for Box.

    ``kind`` is "auto", "categorical" or "gaussian"; a kind that does not fit the action
    space, and spaces neither handles (MultiDiscrete, Dict, ...), raise with a message.
    """
    if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 1:
        raise TypeError(f"observations must be a flat Box, got {observation_space}; "
                        "image or dict observations are not supported")
    obs_dim = observation_space.shape[0]
    if isinstance(action_space, gym.spaces.Discrete):
        fits = "categorical"
    elif isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1:
        fits = "gaussian"
    else:
        raise TypeError(f"action space {action_space} is not supported: the policies handle "
                        "Discrete (CategoricalPolicy) and flat Box (GaussianPolicy) spaces")
    if kind not in ("auto", "categorical", "gaussian"):
        raise ValueError(f"policy kind must be auto, categorical or gaussian, got {kind!r}")
    if kind != "auto" and kind != fits:
        raise TypeError(f"a {kind} policy does not fit the action space {action_space}; "
                        f"it needs a {fits} policy")
    if fits == "categorical":
        return CategoricalPolicy(obs_dim, int(action_space.n),
                                 (64, 64) if hidden is None else hidden, activation)
    return GaussianPolicy(obs_dim, action_space.shape[0], (64,) if hidden is None else hidden,
                          activation, log_std_init)


def policy_for(settings, observation_space: gym.Space, action_space: gym.Space) -> Policy:
    """The policy that training settings (a settings object, or a run's config.json as a
    dict) describe: one function, so a saved run is rebuilt exactly as it was trained."""
    get = settings.get if isinstance(settings, dict) else (
        lambda k, d=None: getattr(settings, k, d))
    hidden = get("hidden")
    return make_policy(observation_space, action_space,
                       None if hidden is None else tuple(hidden), get("activation", "relu"),
                       get("policy", "auto"), get("log_std_init", 0.0))


class NumpyActor:
    """Samples actions from a policy in numpy, reading the torch parameters in place.

    ``act(obs)`` takes obs (N, obs_dim) and returns (actions to store, actions for the env):
    Categorical -> (N,) int64 twice; Gaussian -> the unclipped sample (N, act_dim) and its
    clip to the Box bounds. ``deterministic`` gives argmax / the Gaussian mean.
    """

    NOISE_BLOCK = 1024

    def __init__(self, policy: Policy, rng: np.random.Generator,
                 action_space: gym.Space | None = None):
        net = policy.net if policy.discrete else policy.mean_net
        # .numpy() on a CPU tensor shares its memory: these are views, never stale.
        self.layers = [(m.weight.detach().numpy().T, m.bias.detach().numpy())
                       for m in net if isinstance(m, nn.Linear)]
        self.relu = policy.activation == "relu"
        self.discrete = policy.discrete
        self.rng = rng
        self._block: np.ndarray | None = None
        self._k = 0
        if not self.discrete:
            self.log_std = policy.log_std.detach().numpy()
            low = getattr(action_space, "low", None)
            high = getattr(action_space, "high", None)
            self.low = None if low is None else low.astype(np.float32)
            self.high = None if high is None else high.astype(np.float32)

    def forward(self, obs: np.ndarray) -> np.ndarray:
        """The logits (Categorical) or the mean (Gaussian): (N, n_out)."""
        h = obs
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < last:
                h = np.maximum(h, 0.0, out=h) if self.relu else np.tanh(h, out=h)
        return h

    def _noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """Standard Gumbel (discrete) or normal (Gaussian) noise of ``shape``, drawn from
        ``rng`` in blocks of ``NOISE_BLOCK`` steps: one numpy call per block, not per step."""
        if self._block is None or self._block.shape[1:] != shape or self._k == len(self._block):
            size = (self.NOISE_BLOCK, *shape)
            draw = self.rng.gumbel(size=size) if self.discrete else self.rng.standard_normal(size)
            self._block, self._k = draw.astype(np.float32), 0
        self._k += 1
        return self._block[self._k - 1]

    def act(self, obs: np.ndarray, deterministic: bool = False):
        out = self.forward(obs)
        if self.discrete:
            # Gumbel-max: argmax_a (logits_a + g_a), g ~ Gumbel(0, 1), is a sample of
            # softmax(logits) (exactly, not approximately).
            a = out.argmax(-1) if deterministic else (out + self._noise(out.shape)).argmax(-1)
            return a, a
        a = out if deterministic else out + np.exp(self.log_std) * self._noise(out.shape)
        env_a = a if self.low is None else np.clip(a, self.low, self.high)
        return a, env_a
