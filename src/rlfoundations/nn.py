"""Policies and value networks (lesson 71.2, 71.5 and exercise 3).

* ``CategoricalPolicy``: pi_theta(a|s) = softmax(f_theta(s))_a for a Discrete action space;
  the lesson's network (64-64 ReLU MLP) by default.
* ``GaussianPolicy``: pi_theta(a|s) = N(a; mu_theta(s), diag(exp(log_std))^2) for a Box action
  space, with a state-independent learnable ``log_std`` initialised at 0 (exercise 3).
* ``ValueNetwork``: V_phi(s), the learned baseline / critic.

Acting (``make_actor``): ``NumpyActor`` runs the policy's MLP in numpy on *views* of the
torch parameters (no copy: the optimizer's in-place updates are seen at once). Why by hand:
at batch size 1 a torch forward costs several times the same three matrix products in numpy
(benchmarks/fast_paths.py measures what it wins end to end); the gradient is still computed
by torch, on the whole batch at once, from the very same parameters. ``TorchActor`` is the
plain reference beside it: the policy's own torch forward, the same noise, the same
sampling; ``make_actor`` falls back to it for any network ``NumpyActor`` does not implement
(it checks the layers, it never skips one) and under ``RLF_REFERENCE``, and a test compares
the two on every policy the project builds. They agree to float32 rounding, not bit for bit
(numpy's and torch's matrix products sum in different orders).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlfoundations.normalization import ObservationNormalizer
from rlfoundations.reference import forced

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
    obs_normalizer: ObservationNormalizer | None = None
    """Set when the policy was trained on normalized observations (settings normalize_obs)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (64, 64),
                 activation: str = "relu"):
        super().__init__()
        self.obs_dim, self.n_actions = int(obs_dim), int(n_actions)
        self.net = mlp([self.obs_dim, *hidden, self.n_actions], activation)
        self.activation = activation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    @property
    def network(self) -> nn.Sequential:
        """The MLP from observations to logits."""
        return self.net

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
    obs_normalizer: ObservationNormalizer | None = None
    """Set when the policy was trained on normalized observations (settings normalize_obs)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (64,),
                 activation: str = "relu", log_std_init: float = 0.0):
        super().__init__()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.mean_net = mlp([self.obs_dim, *hidden, self.act_dim], activation)
        self.log_std = nn.Parameter(torch.full((self.act_dim,), float(log_std_init)))
        self.activation = activation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean_net(obs)

    @property
    def network(self) -> nn.Sequential:
        """The MLP from observations to the mean."""
        return self.mean_net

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
    if isinstance(action_space, gym.spaces.Discrete):
        return CategoricalPolicy(obs_dim, int(action_space.n),
                                 (64, 64) if hidden is None else hidden, activation)
    assert isinstance(action_space, gym.spaces.Box)
    return GaussianPolicy(obs_dim, action_space.shape[0], (64,) if hidden is None else hidden,
                          activation, log_std_init)


def policy_for(settings, observation_space: gym.Space, action_space: gym.Space) -> Policy:
    """The policy that training settings (a settings object, or a run's config.json as a
    dict) describe: one function, so a saved run is rebuilt exactly as it was trained."""
    get = settings.get if isinstance(settings, dict) else (
        lambda k, d=None: getattr(settings, k, d))
    hidden = get("hidden")
    algo = get("algo", "")
    if algo in ("dqn", "sac", "td3"):
        from rlfoundations.qnets import offpolicy_policy  # it builds on this module

        return offpolicy_policy(algo, hidden, get("activation", "relu"), observation_space,
                                action_space)  # type: ignore[return-value]
    return make_policy(observation_space, action_space,
                       None if hidden is None else tuple(hidden), get("activation", "relu"),
                       get("policy", "auto"), get("log_std_init", 0.0))


def value_for(policy: Policy, obs_dim: int, hidden: Sequence[int], activation: str,
              shared_trunk: bool) -> ValueNetwork:
    """V_phi(s): its own MLP, or (``shared_trunk``) the policy's hidden layers plus one head.

    Sharing saves a forward pass but couples the two losses through the trunk (vf_coef
    weighs them); separate networks are the default, as in Stable-Baselines3's MLP policies.
    """
    if not shared_trunk:
        return ValueNetwork(obs_dim, hidden, activation)
    body = policy.network
    last = body[-1]
    assert isinstance(last, nn.Linear)
    value = ValueNetwork(obs_dim, (1,), activation)
    value.net = nn.Sequential(*list(body)[:-1], nn.Linear(last.in_features, 1))
    return value


def orthogonal_init(policy: Policy, value: ValueNetwork | None = None) -> None:
    """Orthogonal weights, zero biases: gain sqrt(2) for hidden layers, 0.01 for the policy's
    output layer (near-uniform logits, a mean near 0), 1 for the value head (Saxe et al.
    2014; the initialization of Stable-Baselines3's ``ortho_init`` and CleanRL)."""

    def init(net: nn.Sequential, head_gain: float, skip: set[int]) -> None:
        linears = [m for m in net if isinstance(m, nn.Linear)]
        for i, layer in enumerate(linears):
            if id(layer) in skip:  # a shared trunk is initialised once, with the policy
                continue
            nn.init.orthogonal_(layer.weight, head_gain if i == len(linears) - 1
                                else math.sqrt(2.0))
            nn.init.zeros_(layer.bias)

    init(policy.network, 0.01, set())
    if value is not None:
        init(value.net, 1.0, {id(m) for m in policy.network})


class UnsupportedPolicy(TypeError):
    """NumpyActor does not implement this network (``make_actor`` then uses TorchActor)."""


class Actor:
    """Samples actions from a policy: ``act(obs)`` takes obs (N, obs_dim) and returns
    (actions to store, actions for the env). Categorical -> (N,) int64 twice; Gaussian ->
    the unclipped sample (N, act_dim) and its clip to the Box bounds. ``deterministic``
    gives argmax / the Gaussian mean. Subclasses provide ``forward`` (logits or mean)."""

    NOISE_BLOCK = 1024

    def __init__(self, policy: Policy, rng: np.random.Generator,
                 action_space: gym.Space | None = None):
        self.discrete = policy.discrete
        self.rng = rng
        self._block: np.ndarray | None = None
        self._k = 0
        if not self.discrete:
            assert isinstance(policy, GaussianPolicy)
            # .numpy() on a CPU tensor shares its memory: a view, never stale
            self.log_std = policy.log_std.detach().numpy()
            low = getattr(action_space, "low", None)
            high = getattr(action_space, "high", None)
            self.low = None if low is None else low.astype(np.float32)
            self.high = None if high is None else high.astype(np.float32)

    def forward(self, obs: np.ndarray) -> np.ndarray:
        """The logits (Categorical) or the mean (Gaussian): (N, n_out)."""
        raise NotImplementedError

    def rng_state(self) -> tuple[dict, np.ndarray | None]:
        """(the Generator's state and position in the noise block, the block): what the
        next actions depend on besides the parameters, for checkpoints."""
        return {"rng": self.rng.bit_generator.state, "k": self._k}, self._block

    def set_rng_state(self, state: dict, block: np.ndarray | None) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._k = int(state["k"])
        self._block = None if block is None else np.array(block, dtype=np.float32)

    def _noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """Standard Gumbel (discrete) or normal (Gaussian) noise of ``shape``, drawn from
        ``rng`` in blocks of ``NOISE_BLOCK`` steps: one numpy call per block, not per step."""
        if self._block is None or self._block.shape[1:] != shape or self._k == len(self._block):
            size = (self.NOISE_BLOCK, *shape)
            draw = self.rng.gumbel(size=size) if self.discrete else self.rng.standard_normal(size)
            self._block, self._k = draw.astype(np.float32), 0
        self._k += 1
        return self._block[self._k - 1]

    def act(self, obs: np.ndarray, deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        out = self.forward(obs)
        if self.discrete:
            # Gumbel-max: argmax_a (logits_a + g_a), g ~ Gumbel(0, 1), is a sample of
            # softmax(logits) (exactly, not approximately).
            a = out.argmax(-1) if deterministic else (out + self._noise(out.shape)).argmax(-1)
            return a, a
        a = out if deterministic else out + np.exp(self.log_std) * self._noise(out.shape)
        if self.low is None or self.high is None:
            return a, a
        # np.clip(a, low, high) without its Python wrapper (a fixed cost on every step):
        # the same floats, NaN included.
        return a, np.minimum(np.maximum(a, self.low), self.high)


class TorchActor(Actor):
    """The reference actor: the policy's own torch forward (any network), then the same
    noise and sampling as NumpyActor."""

    def __init__(self, policy: Policy, rng: np.random.Generator,
                 action_space: gym.Space | None = None):
        super().__init__(policy, rng, action_space)
        self.policy = policy

    def forward(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.policy(torch.as_tensor(obs, dtype=torch.float32)).numpy()


class NumpyActor(Actor):
    """The fast actor: the policy's MLP (Linear, then activation and Linear alternately, the
    networks ``mlp`` builds) as numpy matrix products on views of the torch parameters.
    Any other network raises UnsupportedPolicy: nothing is skipped silently."""

    def __init__(self, policy: Policy, rng: np.random.Generator,
                 action_space: gym.Space | None = None):
        if type(policy) not in (CategoricalPolicy, GaussianPolicy):
            raise UnsupportedPolicy(f"NumpyActor implements CategoricalPolicy and "
                                    f"GaussianPolicy, not {type(policy).__name__}")
        act_type = ACTIVATIONS.get(policy.activation)
        modules = list(policy.network)
        for i, m in enumerate(modules):
            want = nn.Linear if i % 2 == 0 else act_type
            if type(m) is not want:
                raise UnsupportedPolicy(
                    f"NumpyActor cannot run layer {i} ({type(m).__name__}) of the policy; it "
                    f"implements Linear layers with {policy.activation} between them")
        if len(modules) % 2 == 0:
            raise UnsupportedPolicy("NumpyActor: the policy network must end with a Linear")
        super().__init__(policy, rng, action_space)
        # .numpy() on a CPU tensor shares its memory: these are views, never stale.
        self.layers = [(m.weight.detach().numpy().T, m.bias.detach().numpy())
                       for m in modules[::2] if isinstance(m, nn.Linear)]  # all are, above
        self.relu = policy.activation == "relu"

    def forward(self, obs: np.ndarray) -> np.ndarray:
        h = obs
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < last:
                h = np.maximum(h, 0.0, out=h) if self.relu else np.tanh(h, out=h)
        return h


def make_actor(policy: Policy, rng: np.random.Generator,
               action_space: gym.Space | None = None) -> Actor:
    """NumpyActor where it implements the policy's network, else TorchActor (always
    TorchActor under ``RLF_REFERENCE``, ``rlfoundations.reference``). A network with its own
    ``actor(rng, action_space)`` (the off-policy family's, ``rlfoundations.qnets``) makes its
    own."""
    own = getattr(policy, "actor", None)
    if own is not None:
        return own(rng, action_space)
    if forced():
        return TorchActor(policy, rng, action_space)
    try:
        return NumpyActor(policy, rng, action_space)
    except UnsupportedPolicy:
        return TorchActor(policy, rng, action_space)
