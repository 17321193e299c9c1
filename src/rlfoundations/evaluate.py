"""Evaluation of a policy: deterministic episodes on their own seeded envs, and GIFs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rlfoundations.envs import make_env, prepare_rendering
from rlfoundations.nn import Policy, make_actor
from rlfoundations.rollout import Collector
from rlfoundations.runs import atomic_write


class Evaluator:
    """``episodes`` episodes at once, one per env, with the deterministic policy (argmax,
    or the Gaussian mean). The envs are seeded once (``seed``), so successive evaluations
    see fresh start states from one reproducible stream. ``lean``: as ``make_env``'s."""

    def __init__(self, policy: Policy, env_id: str, episodes: int = 20, seed: int = 10_000,
                 lean: bool = True):
        self.envs = make_env(env_id, episodes, lean=lean)
        actor = make_actor(policy, np.random.default_rng(seed), self.envs.single_action_space)
        self.collector = Collector(self.envs, actor, seed, transform=frozen_transform(policy))

    def __call__(self) -> np.ndarray:
        """The returns of one evaluation, (episodes,)."""
        return np.asarray(self.collector.episodes(deterministic=True).episode_returns)

    def close(self) -> None:
        self.envs.close()


def frozen_transform(policy: Policy):
    """The policy's observation normalization with its statistics frozen (evaluation must
    not move them), or None when it has none."""
    norm = policy.obs_normalizer
    return None if norm is None else norm.normalize


def record_gif(policy: Policy, env_id: str, path: str | Path, seed: int = 0,
               max_frames: int = 1000, fps: int = 30) -> tuple[Path, float]:
    """One deterministic episode rendered to an animated GIF; returns (path, its return)."""
    import gymnasium as gym
    import imageio.v3 as iio

    prepare_rendering(env_id)  # headless: SDL's dummy driver, MuJoCo's EGL
    env = gym.make(env_id, render_mode="rgb_array")
    actor = make_actor(policy, np.random.default_rng(seed), env.action_space)
    transform = frozen_transform(policy)
    obs, _ = env.reset(seed=seed)
    frames: list[np.ndarray] = [np.asarray(env.render())]
    total = 0.0
    for _ in range(max_frames):
        x = np.asarray(obs, dtype=np.float32)[None]
        _, env_action = actor.act(x if transform is None else transform(x), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(env_action[0])
        total += float(reward)
        frames.append(np.asarray(env.render()))
        if terminated or truncated:
            break
    env.close()
    path = Path(path)
    data = iio.imwrite("<bytes>", np.stack(frames[::2]), extension=".gif",
                       duration=int(2000 / fps), loop=0)
    assert isinstance(data, bytes)  # imageio returns the encoded file for "<bytes>"
    atomic_write(path, data)
    return path, total


def load_policy(run_dir: str | Path) -> tuple[Policy, dict]:
    """The trained policy of a run directory and its config (nothing is unpickled)."""
    import torch

    from rlfoundations.nn import policy_for
    from rlfoundations.runs import MODEL_FILE, load_modules, read_json

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"{run_dir} is not a run directory")
    config = read_json(run_dir / "config.json")
    if "env" not in config:
        raise ValueError(f"{run_dir / 'config.json'}: missing field 'env'")
    envs = make_env(config["env"], 1)
    policy = policy_for(config, envs.single_observation_space, envs.single_action_space)
    envs.close()
    tensors = load_modules(run_dir / MODEL_FILE, {"policy": policy})
    if config.get("normalize_obs"):
        from rlfoundations.checkpoint import load_state_tensors
        from rlfoundations.normalization import ObservationNormalizer

        if not any(k.startswith("obs_norm.") for k in tensors):
            raise ValueError(f"{run_dir / MODEL_FILE}: config.json says normalize_obs, but the "
                             "model file holds no obs_norm statistics")
        norm = ObservationNormalizer(policy.obs_dim, config.get("clip_obs", 10.0))
        load_state_tensors({"obs_norm": norm}, tensors)
        policy.obs_normalizer = norm.eval()
    if not all(bool(torch.isfinite(p).all()) for p in policy.parameters()):
        raise ValueError(f"{run_dir / MODEL_FILE}: the policy has non-finite weights (NaN or "
                         "inf): the run diverged; retrain with a smaller lr")
    return policy, config
