"""Pieces every algorithm uses: the optimizer, flattening a batch, the value network."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from torch import nn

from rlfoundations.nn import Policy, ValueNetwork
from rlfoundations.rollout import Batch


def adam(params: Iterable[nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam, fused where this torch build offers it on the CPU (about 3x cheaper a step)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # pragma: no cover - older torch builds
        return torch.optim.Adam(params, lr=lr, foreach=True)


def unique_parameters(*modules: nn.Module | None) -> list[nn.Parameter]:
    """The parameters of ``modules``, each once (a shared trunk appears in two modules)."""
    seen: dict[int, nn.Parameter] = {}
    for m in modules:
        if m is not None:
            for p in m.parameters():
                seen.setdefault(id(p), p)
    return list(seen.values())


def make_value(policy: Policy, obs_dim: int, hidden, activation: str,
               shared_trunk: bool) -> ValueNetwork:
    """V_phi(s): its own MLP, or (``shared_trunk``) the policy's hidden layers plus one head.

    Sharing saves a forward pass but couples the two losses through the trunk (vf_coef
    weighs them); separate networks are the default, as in Stable-Baselines3's MLP policies.
    """
    if not shared_trunk:
        return ValueNetwork(obs_dim, hidden or (64, 64), activation)
    body = policy.net if policy.discrete else policy.mean_net
    trunk = list(body)[:-1]
    value = ValueNetwork(obs_dim, (1,), activation)
    value.net = nn.Sequential(*trunk, nn.Linear(body[-1].in_features, 1))
    return value


def flat(batch: Batch, *arrays: np.ndarray) -> list[torch.Tensor]:
    """obs, actions and any (T, N) arrays at the valid steps, as torch tensors (M, ...)."""
    valid = batch.valid
    out = [torch.from_numpy(np.ascontiguousarray(batch.obs[:-1][valid])),
           torch.from_numpy(np.ascontiguousarray(batch.actions[valid]))]
    out += [torch.from_numpy(np.ascontiguousarray(a[valid], dtype=np.float32)) for a in arrays]
    return out


@torch.no_grad()
def values_of(value: ValueNetwork, obs: np.ndarray) -> np.ndarray:
    """V(s) for obs of shape (T+1, N, obs_dim) -> (T+1, N), float64."""
    shape = obs.shape[:-1]
    v = value(torch.from_numpy(obs.reshape(-1, obs.shape[-1])))
    return v.numpy().astype(np.float64).reshape(shape)


def grad_norm(params: list[nn.Parameter], max_norm: float | None) -> float:
    """The global L2 norm of the gradients (before clipping), clipped to ``max_norm`` if set."""
    if max_norm is not None:
        return float(torch.nn.utils.clip_grad_norm_(params, max_norm))
    grads = [p.grad for p in params if p.grad is not None]
    return float(torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads))))
