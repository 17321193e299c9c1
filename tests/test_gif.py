"""GIFs of an episode: the camera keeps the robot in the picture, and only the frames the
GIF keeps are rendered."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image, ImageSequence

pytest.importorskip("mujoco")

from rlfoundations import evaluate  # noqa: E402
from rlfoundations.envs import needs_mujoco  # noqa: E402
from rlfoundations.evaluate import record_gif, render_env  # noqa: E402
from rlfoundations.settings import builtin_presets  # noqa: E402

ROBOTS = sorted({env_id for algo in ("reinforce", "a2c", "ppo")
                 for env_id in builtin_presets(algo) if needs_mujoco(env_id)})


def robot_pixels(env) -> int:
    """How many pixels of the rendered frame show the robot: the frame against the same
    view with the robot's geoms (every geom not on the world body) made transparent, which
    takes its reflection and shadow with it."""
    model = env.unwrapped.model
    frame = np.asarray(env.render(), dtype=np.int16)
    rgba = model.geom_rgba.copy()
    model.geom_rgba[model.geom_bodyid != 0, 3] = 0.0
    try:
        empty = np.asarray(env.render(), dtype=np.int16)
    finally:
        model.geom_rgba[:] = rgba
    return int((np.abs(frame - empty).max(axis=2) > 40).sum())


def teleport(env, x: float) -> None:
    """Put the robot's root at x (the first joint: the slider or free joint along x)."""
    u = env.unwrapped
    qpos = u.data.qpos.copy()
    qpos[0] = x
    u.set_state(qpos, u.data.qvel.copy())


@pytest.mark.parametrize("env_id", ROBOTS)
def test_the_camera_keeps_every_preset_robot_in_the_picture(env_id):
    """The robot is stepped, moved far down the floor mid-episode (to the end of its rail
    for the inverted pendulums), and stepped on: at every check at least a third of the
    pixels it had at the start still show it. Gymnasium's default free camera loses every
    robot that walks, at the first check after the move."""
    env = render_env(env_id, (96, 96))
    try:
        env.reset(seed=0)
        model = env.unwrapped.model
        model.vis.quality.shadowsize, model.vis.quality.offsamples = 256, 0  # quicker frames
        far = float(model.jnt_range[0, 1]) if model.jnt_limited[0] else 10.0
        action = np.full(env.action_space.shape, 0.3, dtype=np.float32)
        start = robot_pixels(env)
        assert start >= 15, f"{env_id}: the robot is not in the first frame"
        seen = []
        for t in range(1, 61):
            env.step(action)
            if t == 30:
                teleport(env, far)
                seen.append(robot_pixels(env))
            if t in (29, 60):
                seen.append(robot_pixels(env))
    finally:
        env.close()
    assert min(seen) >= start / 3, f"{env_id}: robot pixels {start} at the start, then {seen}"


def _spy_on_render(monkeypatch) -> list[int]:
    """Count the frames record_gif renders (through the env render_env makes)."""
    calls: list[int] = []
    real = evaluate.render_env

    def spied(*args, **kwargs):
        env = real(*args, **kwargs)
        render = env.render

        def counted():
            calls.append(1)
            return render()

        env.render = counted
        return env

    monkeypatch.setattr(evaluate, "render_env", spied)
    return calls


def _policy(env_id: str):
    import gymnasium as gym
    import torch

    from rlfoundations.nn import policy_for

    torch.manual_seed(0)
    env = gym.make(env_id)
    policy = policy_for({"hidden": [8]}, env.observation_space, env.action_space)
    env.close()
    return policy


@pytest.mark.parametrize("env_id, size, stride", [("CartPole-v1", (60, 40), 2),
                                                  ("Hopper-v5", (64, 48), 5)])
def test_only_the_kept_frames_are_rendered(env_id, size, stride, tmp_path, monkeypatch):
    """One render per GIF frame: the reset state, every stride-th step (the GIF plays at the
    env's speed at about 25 frames/s: CartPole's 50 steps/s keep every 2nd, Hopper's 125
    every 5th) and the last step; not one per step."""
    calls = _spy_on_render(monkeypatch)
    rec = record_gif(_policy(env_id), env_id, tmp_path / "a.gif", seed=0, max_frames=41,
                     size=size)
    assert rec.steps >= 2 * stride  # an episode long enough for the count to tell
    assert len(calls) == rec.frames == 1 + -(-rec.steps // stride) < rec.steps
    assert rec.size == size and iio.imread(rec.path, index=None).shape[1:3] == size[::-1]
    # Each frame is shown for its stride steps of 1/50 s or 1/125 s: 40 ms, real time (the
    # writer may merge identical neighbours into one frame, adding their durations).
    with Image.open(rec.path) as gif:
        durations = [frame.info["duration"] for frame in ImageSequence.Iterator(gif)]
    assert len(durations) <= rec.frames and sum(durations) == 40 * rec.frames


def test_gif_size_is_checked():
    with pytest.raises(ValueError, match="gif_size"):
        render_env("CartPole-v1", (8, 4000))
