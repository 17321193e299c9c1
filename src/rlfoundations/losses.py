"""PPO's clipped losses, torch only: the on-policy PPO (``algos.ppo``) and the RLHF
fine-tuner (``rlhf.finetune``) both use them, and the fine-tuner must not import Gymnasium
(which ``rlfoundations.algos`` does) to get them."""

from __future__ import annotations

import torch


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
