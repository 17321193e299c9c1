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
