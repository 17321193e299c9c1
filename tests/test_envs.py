import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

from rlfoundations.envs import make_env
from rlfoundations.envs.pendulum import PendulumVectorEnv
from rlfoundations.envs.serial import SerialVectorEnv


def test_make_env_picks_implementation():
    assert isinstance(make_env("CartPole-v1", 8).unwrapped, CartPoleVectorEnv)
    assert isinstance(make_env("CartPole-v1", 1), SerialVectorEnv)
    assert isinstance(make_env("Pendulum-v1", 4), PendulumVectorEnv)
    assert isinstance(make_env("MountainCar-v0", 4), SerialVectorEnv)


def test_unknown_env_has_hint():
    with pytest.raises(ValueError, match="unknown environment 'CartPole-v9'.*Try CartPole-v1"):
        make_env("CartPole-v9", 1)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        make_env("CartPole-v1", 0)


def test_serial_env_matches_gymnasium_sync_vector_env():
    ours = make_env("CartPole-v1", 2)
    ref = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * 2)
    o1, _ = ours.reset(seed=3)
    o2, _ = ref.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    for _ in range(600):  # several episodes, through next-step autoresets
        a = rng.integers(0, 2, size=2)
        s1, s2 = ours.step(a), ref.step(a)
        for x, y in zip(s1[:4], s2[:4], strict=True):
            np.testing.assert_array_equal(x, y)


def test_missing_env_dependency_is_a_clear_error():
    try:
        import Box2D  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("Box2D is installed here")
    with pytest.raises(ValueError, match="LunarLander-v3 needs a package that is not installed"):
        make_env("LunarLander-v3", 1)


def test_mujoco_env_loads_and_steps():
    pytest.importorskip("mujoco")
    envs = make_env("Hopper-v5", 2)
    assert isinstance(envs, SerialVectorEnv)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 11)
    obs2, reward, terminated, truncated, _ = envs.step(np.zeros((2, 3)))
    assert obs2.shape == (2, 11) and reward.shape == (2,) and not np.array_equal(obs, obs2)
    envs.close()


def _training_env(env_id):
    envs = make_env(env_id, 1)
    return envs.envs[0], envs


def _render_env(env_id):
    from rlfoundations.evaluate import render_env

    env = render_env(env_id, (64, 64))  # no frame is rendered: cheap
    return env, env


@pytest.mark.parametrize("factory", [_training_env, _render_env], ids=["make_env", "render_env"])
def test_mujoco_asset_deprecation_is_dropped_and_other_warnings_printed(factory, tmp_path,
                                                                       monkeypatch, capfd):
    # MuJoCo 4.2 warns about HalfCheetah's settotalmass at every make, and appends it to
    # MUJOCO_LOG.TXT in the working directory; a warning about the simulation still shows.
    mujoco = pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(None)  # as in a fresh process
    try:
        env, owner = factory("HalfCheetah-v5")
        assert env.unwrapped.model.body_mass.sum() == pytest.approx(14.0)  # applied
        data = env.unwrapped.data
        data.qvel[:] = np.nan
        mujoco.mj_step(env.unwrapped.model, data)
        owner.close()
    finally:
        mujoco.set_mju_user_warning(previous)
    err = capfd.readouterr().err
    assert "settotalmass" not in err
    assert "WARNING: Nan, Inf or huge value" in err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_missing_mujoco_is_a_one_line_error(monkeypatch):
    import sys

    # Pretend MuJoCo is not installed: `import mujoco` fails, and Gymnasium's MuJoCo modules
    # (possibly imported by another test in this process) must be imported afresh.
    for name in [m for m in sys.modules if m.startswith("gymnasium.envs.mujoco")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "mujoco", None)
    with pytest.raises(ValueError) as info:
        make_env("HalfCheetah-v5", 1)
    message = str(info.value)
    assert "pip install 'rlfoundations[mujoco]'" in message and "HalfCheetah-v5" in message
    assert "\n" not in message


def test_prepare_rendering_defaults_mujoco_gl_only_for_mujoco(monkeypatch):
    from rlfoundations.envs import needs_mujoco, prepare_rendering

    assert needs_mujoco("Walker2d-v5") and not needs_mujoco("CartPole-v1")
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    prepare_rendering("CartPole-v1")
    assert "MUJOCO_GL" not in os.environ
    prepare_rendering("Hopper-v5")
    assert os.environ["MUJOCO_GL"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    prepare_rendering("Hopper-v5")
    assert os.environ["MUJOCO_GL"] == "osmesa"  # the user's choice is kept
