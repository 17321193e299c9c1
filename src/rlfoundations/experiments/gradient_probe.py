"""The variance of policy-gradient estimators, measured at fixed parameters theta.

From K episodes tau_1..tau_K of pi_theta, each estimator gives one gradient per episode,

    g_k = grad_theta sum_t log pi_theta(a_t|s_t) w_t(tau_k)

with weights w_t:

    total return     R(tau) = sum_k gamma^k r_k for every t (before using causality)
    reward-to-go     G_t = sum_{k>=t} gamma^{k-t} r_k (the lesson's REINFORCE)
    normalized G_t   (G_t - mean) / (std + 1e-8) within the episode (the lesson's default)
    G_t - b          G_t minus b_t, the mean G_t of the *other* episodes still running at t
                     (leave-one-out, so b does not depend on the episode: no bias)

(total return and gamma^t G_t estimate the same gradient, that of the discounted return;
the lesson's G_t drops the gamma^t, as most implementations do. Normalizing changes the
estimator's scale and, episode by episode, its direction.)

and we report, over the K gradients (``rlfoundations.stats.gradient_stats``): the norm of
their mean, the total variance E||g - mean||^2 (the trace of the covariance), the
scale-free relative variance E||g - mean||^2 / ||mean||^2 (normalization rescales
gradients, so only this compares estimators fairly), and the mean cosine between one
episode's gradient and the mean of the others (how often a single episode points the right
way).
"""

from __future__ import annotations

import numpy as np
import torch

from rlfoundations.advantages import discounted_cumsum
from rlfoundations.envs import check_env_id, make_env
from rlfoundations.evaluate import frozen_transform
from rlfoundations.nn import Policy, make_actor, make_policy
from rlfoundations.rollout import Collector
from rlfoundations.stats import gradient_stats


def weights(rewards: np.ndarray, valid: np.ndarray, gamma: float) -> dict[str, np.ndarray]:
    """Each estimator's weights w_t, (T, K), zero outside the episodes."""
    r = np.where(valid, rewards, 0.0)
    G = discounted_cumsum(r, gamma)
    n = valid.sum(0)
    mean = (G * valid).sum(0) / n
    std = np.sqrt((((G - mean) * valid) ** 2).sum(0) / np.maximum(n - 1, 1))
    # b_t for episode k: the mean G_t over the other episodes still running at t
    others = valid.sum(1, keepdims=True) - valid
    total = (G * valid).sum(1, keepdims=True) - G * valid
    b = np.where(others > 0, total / np.maximum(others, 1), 0.0)
    discounted_return = (r * gamma ** np.arange(len(r))[:, None]).sum(0)
    out = {"total return": np.broadcast_to(discounted_return, r.shape),
           "reward-to-go": G,
           "normalized G_t": (G - mean) / (std + 1e-8),
           "G_t - b": G - b}
    return {k: np.where(valid, v, 0.0) for k, v in out.items()}


def per_episode_gradients(policy: Policy, obs: np.ndarray, actions: np.ndarray,
                          w: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """g_k for each episode k: (K, n_params)."""
    params = list(policy.parameters())
    grads = []
    for k in range(valid.shape[1]):
        n = int(valid[:, k].sum())
        log_prob, _ = policy.log_prob_entropy(torch.from_numpy(obs[:n, k]),
                                              torch.from_numpy(actions[:n, k]))
        loss = (log_prob * torch.from_numpy(w[:n, k].astype(np.float32))).sum()
        g = torch.autograd.grad(loss, params)
        grads.append(torch.cat([x.reshape(-1) for x in g]).numpy())
    return np.stack(grads)


def probe(env: str = "CartPole-v1", episodes: int = 64, seed: int = 0, gamma: float = 0.99,
          policy: Policy | None = None) -> dict[str, dict[str, float]]:
    """Measure every estimator at ``policy`` (default: a fresh one from ``seed``)."""
    if episodes < 2:
        raise ValueError(f"episodes must be >= 2 to measure a variance, got {episodes}")
    envs = make_env(env, episodes)
    if policy is None:
        torch.manual_seed(seed)
        policy = make_policy(envs.single_observation_space, envs.single_action_space)
    actor = make_actor(policy, np.random.default_rng(seed), envs.single_action_space)
    batch = Collector(envs, actor, seed, check_env_id(env).max_episode_steps or 1000,
                      transform=frozen_transform(policy)).episodes()
    envs.close()
    results = {}
    for name, w in weights(batch.rewards, batch.valid, gamma).items():
        g = per_episode_gradients(policy, batch.obs, batch.actions, w, batch.valid)
        results[name] = gradient_stats(g)
    results["_episodes"] = {"count": episodes,
                            "mean_return": float(np.mean(batch.episode_returns)),
                            "mean_length": float(np.mean(batch.episode_lengths))}
    return results
