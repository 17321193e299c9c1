"""Evaluation of a policy: deterministic episodes on their own seeded envs, and GIFs."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rlfoundations.envs import allow_import as allow
from rlfoundations.envs import (
    check_trusted_env_id,
    make_env,
    needs_mujoco,
    prepare_rendering,
    quiet_asset_warnings,
)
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


GIF_FPS = 25
"""Target frame rate of a GIF: the episode is shown at its real speed, one frame every
``round(render_fps / GIF_FPS)`` env steps (Hopper's 125 steps/s: every 5th; CartPole's 50:
every 2nd; HalfCheetah's 20: every step). 25 frames/s, 40 ms a frame, because a GIF counts
time in hundredths of a second."""

# Side of the shadow map MuJoCo renders for each frame (the robots' models ask for 4096).
# Without a GPU, EGL renders in software and a map that size is a large part of each frame's
# cost; at a GIF's few hundred pixels 1024 looks the same.
GIF_SHADOW_SIZE = 1024


@dataclass(frozen=True)
class Recording:
    """What :func:`record_gif` wrote."""

    path: Path
    episode_return: float
    steps: int
    """Env steps of the episode."""
    frames: int
    """Frames in the GIF, each rendered once."""
    size: tuple[int, int]
    """(width, height) in pixels."""
    seconds: float
    """Wall-clock time of the whole recording: the episode, its rendering, the encoding."""


def check_gif_size(size: tuple[int, int] | None) -> tuple[int, int] | None:
    """``size`` as (width, height) ints, or None; a ValueError naming it when not one."""
    if size is None:
        return None
    if (not isinstance(size, (tuple, list)) or len(size) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in size)
            or not all(16 <= x <= 4096 for x in size)):
        raise ValueError(f"gif_size must be (width, height), two ints in [16, 4096]; "
                         f"got {size!r}")
    return int(size[0]), int(size[1])


def render_env(env_id: str, size: tuple[int, int] | None = None):
    """``env_id`` made to render ``rgb_array`` frames headless (``prepare_rendering``).

    MuJoCo robots render ``size`` = (width, height) pixels (None: Gymnasium's 480 x 480)
    from their model's "track" camera: MuJoCo keeps it at a fixed offset from the centre of
    mass of the torso's subtree (``mode="trackcom"``), so the robot stays in the picture
    however far it runs. Gymnasium's v5 envs (1.4) do not follow it by default: they render
    from the free camera, for which the ``trackbodyid`` of their camera settings is ignored
    (tracking needs ``mjCAMERA_TRACKING``). A model without a "track" camera (the inverted
    pendulums) keeps the env's view, moved back if need be until the whole rail of its cart
    is in it. Other envs render at their own size (CartPole 600 x 400); ``record_gif``
    resizes their frames to ``size``.
    """
    import gymnasium as gym

    prepare_rendering(env_id)  # headless: SDL's dummy driver, MuJoCo's EGL
    size = check_gif_size(size)
    if not needs_mujoco(env_id):
        return gym.make(env_id, render_mode="rgb_array")
    import mujoco

    quiet_asset_warnings()

    width, height = size or (480, 480)

    def make(**camera):
        env = gym.make(env_id, render_mode="rgb_array", width=width, height=height, **camera)
        quality = env.unwrapped.model.vis.quality  # read when the first frame is rendered
        quality.shadowsize = min(quality.shadowsize, GIF_SHADOW_SIZE)
        return env

    env = make(camera_name="track")
    model = env.unwrapped.model
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track") == -1:
        config = _rail_in_view(model, env.unwrapped.mujoco_renderer.default_cam_config or {},
                               width / height)
        if config is not None:
            env.close()
            env = make(default_camera_config=config)
    return env


def _rail_in_view(model, config: dict, aspect: float) -> dict | None:
    """The free camera's settings moved back so that a cart on a slider (the model's first
    joint, limited) shows at both ends of its rail in a frame of width / height ``aspect``;
    None when they already show it."""
    import math

    import mujoco

    if not (model.njnt and model.jnt_type[0] == mujoco.mjtJoint.mjJNT_SLIDE
            and model.jnt_limited[0]):
        return None
    half_width = float(np.abs(model.jnt_range[0]).max()) + 0.3  # the cart and its pole
    tan_half_fovx = math.tan(math.radians(model.vis.global_.fovy) / 2) * min(1.0, aspect)
    distance = half_width / tan_half_fovx
    if distance <= config.get("distance", model.stat.extent):
        return None
    return {**config, "distance": distance}


def record_gif(policy: Policy, env_id: str, path: str | Path, seed: int = 0,
               max_frames: int = 1000, fps: int = GIF_FPS,
               size: tuple[int, int] | None = None) -> Recording:
    """One deterministic episode (at most ``max_frames`` env steps) as an animated GIF.

    Only the frames the GIF keeps are rendered: the reset state, one every
    ``stride = max(1, round(render_fps / fps))`` steps and the last, each shown for
    ``stride / render_fps`` seconds, so the GIF plays at the episode's real speed.
    ``size``: (width, height), None for the env's own (480 x 480 for the MuJoCo robots);
    see :func:`render_env`."""
    import imageio.v3 as iio

    start = time.perf_counter()
    size = check_gif_size(size)
    env = render_env(env_id, size)
    env_fps = float(env.metadata.get("render_fps") or fps)
    stride = max(1, round(env_fps / fps))
    try:
        total, steps, frames = _rendered_episode(policy, env, seed, max_frames, stride)
    finally:
        env.close()
    video = _resized(np.stack(frames), size)
    path = Path(path)
    data = iio.imwrite("<bytes>", video, extension=".gif",
                       duration=round(1000 * stride / env_fps), loop=0)
    assert isinstance(data, bytes)  # imageio returns the encoded file for "<bytes>"
    atomic_write(path, data)
    height, width = video.shape[1:3]
    return Recording(path, total, steps, len(frames), (width, height),
                     time.perf_counter() - start)


def _rendered_episode(policy: Policy, env, seed: int, max_steps: int, stride: int
                      ) -> tuple[float, int, list[np.ndarray]]:
    """(return, steps, frames) of one deterministic episode, rendering only the frames
    kept: the reset state, every ``stride``-th step and the last one."""
    actor = make_actor(policy, np.random.default_rng(seed), env.action_space)
    transform = frozen_transform(policy)
    obs, _ = env.reset(seed=seed)
    frames: list[np.ndarray] = [np.asarray(env.render())]
    total, t = 0.0, 0
    for t in range(1, max_steps + 1):
        x = np.asarray(obs, dtype=np.float32)[None]
        _, env_action = actor.act(x if transform is None else transform(x), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(env_action[0])
        total += float(reward)
        done = terminated or truncated
        if t % stride == 0 or done or t == max_steps:
            frames.append(np.asarray(env.render()))
        if done:
            break
    return total, t, frames


def _resized(video: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Frames (T, H, W, 3) at ``size`` = (width, height) (unchanged when they have it)."""
    if size is None or (video.shape[2], video.shape[1]) == tuple(size):
        return video
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(f).resize(size, Image.Resampling.LANCZOS))
                     for f in video])


def load_policy(run_dir: str | Path, allow_import: Sequence[str] = ()) -> tuple[Policy, dict]:
    """The trained policy of a run directory and its config (nothing is unpickled).

    An env id of the form ``module:Env-v0`` in its config.json imports ``module`` only if
    ``allow_import`` names it (a received run directory chooses no import)."""
    import torch

    from rlfoundations.nn import policy_for
    from rlfoundations.runs import MODEL_FILE, load_modules, read_json

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotADirectoryError(f"{run_dir} is not a run directory")
    config = read_json(run_dir / "config.json")
    if not isinstance(config, dict):
        raise ValueError(f"{run_dir / 'config.json'}: expected a JSON object of settings")
    if "env" not in config:
        raise ValueError(f"{run_dir / 'config.json'}: missing field 'env'")
    allow(list(allow_import))
    check_trusted_env_id(config["env"], run_dir / "config.json")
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
        try:
            load_state_tensors({"obs_norm": norm}, tensors)
        except KeyError as exc:
            raise ValueError(f"{run_dir / MODEL_FILE}: no tensor obs_norm.{exc.args[0]}"
                             ) from None
        except ValueError as exc:  # another dtype or shape than the normalizer's
            raise ValueError(f"{run_dir / MODEL_FILE}: {exc}") from None
        policy.obs_normalizer = norm.eval()
    if not all(bool(torch.isfinite(p).all()) for p in policy.parameters()):
        raise ValueError(f"{run_dir / MODEL_FILE}: the policy has non-finite weights (NaN or "
                         "inf): the run diverged; retrain with a smaller lr")
    return policy, config
