import gymnasium as gym
import numpy as np
import pytest
import torch

from rlfoundations import train
from rlfoundations.algos import A2C, PPO
from rlfoundations.envs.serial import SerialVectorEnv
from rlfoundations.losses import clipped_surrogate
from rlfoundations.rollout import Collector
from rlfoundations.settings import A2CSettings, PPOSettings, load_preset
from rlfoundations.trainer import settings_for
from tests.conftest import CountingEnv


def test_clipped_surrogate_known_ratios():
    ratio = torch.tensor([0.5, 1.0, 1.5, 0.5, 1.5])
    adv = torch.tensor([1.0, 1.0, 1.0, -1.0, -1.0])
    # min(r A, clip(r, 0.8, 1.2) A): 0.5 (unclipped smaller), 1.0, 1.2 (clipped),
    # -0.8 (clipped is smaller), -1.5 (unclipped smaller)
    expected = -torch.tensor([0.5, 1.0, 1.2, -0.8, -1.5]).mean()
    torch.testing.assert_close(clipped_surrogate(ratio, adv, 0.2), expected)


def test_clipped_surrogate_gradient_vanishes_outside_the_clip():
    ratio = torch.tensor([1.5, 0.5], requires_grad=True)
    clipped_surrogate(ratio, torch.tensor([1.0, -1.0]), 0.2).backward()
    # r = 1.5 with A > 0 and r = 0.5 with A < 0: both clipped, no gradient
    torch.testing.assert_close(ratio.grad, torch.zeros(2))


class ConstantValue(torch.nn.Module):
    def __init__(self, c):
        super().__init__()
        self.c = c

    def forward(self, obs):
        return torch.full(obs.shape[:-1], self.c)


@pytest.mark.parametrize("terminate", [False, True])
def test_truncation_bootstraps_on_a_tiny_env(terminate):
    """Rewards 1, 2, 3; V = 10 everywhere; gamma 0.5, lambda 1. Truncated after 3 steps:
    A_2 = 3 + 0.5 * 10 - 10 = -2, A_1 = 2 + 0.5 * 8 - 10 = -4, A_0 = 1 + 0.5 * 6 - 10 = -6.
    Terminated after 3 steps: G = (2.75, 3.5, 3) and A = G - 10."""
    def thunk():
        if terminate:
            return CountingEnv(length=3)
        return gym.wrappers.TimeLimit(CountingEnv(terminate=False), 3)

    s = A2CSettings(env="CartPole-v1", num_envs=1, n_steps=4, gamma=0.5, gae_lambda=1.0)
    envs = SerialVectorEnv([thunk])
    agent = A2C(s, envs.single_observation_space, envs.single_action_space,
                 np.random.default_rng(0))
    agent.value = ConstantValue(10.0)
    batch = Collector(envs, agent.actor, seed=0).steps(4)
    adv, returns, values = agent.advantages(batch, s.gae_lambda)
    expected = [-7.25, -6.5, -7.0] if terminate else [-6.0, -4.0, -2.0]
    np.testing.assert_allclose(adv[:3, 0], expected)
    assert not batch.valid[3, 0]  # the autoreset step


def test_presets_are_used_by_default_and_overridable():
    s = settings_for("ppo", env="CartPole-v1")
    assert (s.num_envs, s.n_steps, s.batch_size) == (8, 32, 256)
    assert settings_for("ppo", env="CartPole-v1", n_steps=64).n_steps == 64
    assert settings_for("ppo", env="CartPole-v1", preset="none").n_steps == 128
    assert settings_for("ppo", env="Pendulum-v1").gamma == 0.9


def test_user_preset_file_is_validated(tmp_path):
    cls = PPOSettings
    good = tmp_path / "good.json"
    good.write_text('{"n_steps": 16, "hidden": [32, 32], "target_kl": null}')
    assert load_preset(cls, "CartPole-v1", str(good)) == {
        "n_steps": 16, "hidden": (32, 32), "target_kl": None}
    bad_key = tmp_path / "bad_key.json"
    bad_key.write_text('{"n_step": 16}')
    with pytest.raises(ValueError, match="unknown setting 'n_step'"):
        load_preset(cls, "CartPole-v1", str(bad_key))
    bad_type = tmp_path / "bad_type.json"
    bad_type.write_text('{"n_steps": "many"}')
    with pytest.raises(TypeError, match="setting 'n_steps': input should be a valid integer"):
        load_preset(cls, "CartPole-v1", str(bad_type))
    not_json = tmp_path / "x.json"
    not_json.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_preset(cls, "CartPole-v1", str(not_json))
    with pytest.raises(FileNotFoundError, match="neither a file nor a built-in"):
        load_preset(cls, "CartPole-v1", str(tmp_path / "missing.json"))


@pytest.mark.parametrize("algo", ["a2c", "ppo"])
@pytest.mark.parametrize("shared", [False, True])
def test_short_runs_on_both_envs(algo, shared):
    for env in ("CartPole-v1", "Pendulum-v1"):
        r = train(algo, env=env, total_timesteps=2048, save=False, quiet=True,
                  eval_episodes=2, shared_trunk=shared)
        assert r["env_steps"] >= 2048 and np.isfinite(r["final_eval_mean"])


def test_shared_trunk_shares_parameters():
    s = PPOSettings(shared_trunk=True)
    space = gym.spaces.Box(-1, 1, (4,), np.float32)
    agent = PPO(s, space, gym.spaces.Discrete(2), np.random.default_rng(0))
    assert agent.policy.net[0].weight is agent.value.net[0].weight
    n_policy = sum(p.numel() for p in agent.policy.parameters())
    assert sum(p.numel() for p in agent.params) == n_policy + 64 + 1  # plus the value head


def test_ppo_cartpole_solves_with_no_flags():
    """Learning test: the CartPole preset reaches a 20-episode evaluation of 475."""
    r = train("ppo", env="CartPole-v1", seed=0, stop_when_solved=True, save=False, quiet=True)
    assert r["solved"] and r["final_eval_mean"] >= 475, r


def test_ppo_pendulum_reaches_minus_250_within_budget():
    """Learning test: the Pendulum preset reaches a 20-episode evaluation of -250 in 60k steps."""
    r = train("ppo", env="Pendulum-v1", seed=0, total_timesteps=60_000, target=-250.0,
              stop_when_solved=True, save=False, quiet=True)
    assert r["solved"] and r["final_eval_mean"] >= -250, r


@pytest.mark.parametrize("algo", ["a2c", "ppo"])
def test_same_seed_same_result(algo):
    runs = [train(algo, env="CartPole-v1", seed=s, total_timesteps=3000, eval_episodes=3,
                  save=False, quiet=True) for s in (4, 4, 5)]
    for r in runs:
        r.pop("train_wall_s"), r.pop("train_cpu_s")
    assert runs[0] == runs[1] and runs[0] != runs[2]


@pytest.mark.parametrize("bad, match", [
    ({"target_kl": 0.0}, "'target_kl': input should be greater than 0"),
    ({"clip_range_vf": -1.0}, "'clip_range_vf': input should be greater than 0"),
    ({"vf_coef": -0.5}, "'vf_coef': input should be greater than or equal to 0"),
    ({"ent_coef": -0.01}, "'ent_coef': input should be greater than or equal to 0"),
    ({"hidden": ()}, "'hidden': tuple should have at least 1 item"),
    ({"hidden": (64, 0)}, "'hidden.1': input should be greater than or equal to 1"),
    ({"n_steps": 0}, "'n_steps': input should be greater than or equal to 1"),
    ({"lr": float("inf")}, "'lr': input should be a finite number"),
    ({"log_std_init": float("nan")}, "'log_std_init': input should be a finite number"),
    ({"batch_size": 2048}, r"batch_size \(2048\) must be at most the rollout"),
    ({"batch_size": 1}, "batch_size must be >= 2 with normalize_advantage"),
    ({"gae_lambda": 1.5}, "'gae_lambda': input should be less than or equal to 1"),
])
def test_ppo_settings_are_checked(bad, match):
    with pytest.raises(ValueError, match=match):
        settings_for("ppo", **bad)


@pytest.mark.parametrize("fast", [False, True])
def test_recompute_advantages_uses_the_critic_each_epoch_left(fast, monkeypatch):
    """Before every epoch but the first, A_t and R_t are GAE on the same scaled rewards with
    the critic as the previous epoch left it; the reward scaler moves once per rollout."""
    from rlfoundations.advantages import gae
    from rlfoundations.algos.base import flat, values_of
    from rlfoundations.envs import make_env

    def agent(recompute: bool) -> tuple[PPO, Collector]:
        s = PPOSettings(env="Pendulum-v1", num_envs=2, n_steps=64, batch_size=32, n_epochs=3,
                        hidden=(16, 16), vf_hidden=(16, 16), normalize_reward=True,
                        fast_update=fast, recompute_advantages=recompute,
                        total_timesteps=10_000)
        envs = make_env(s.env, s.num_envs)
        torch.manual_seed(0)
        a = PPO(s, envs.single_observation_space, envs.single_action_space,
                np.random.default_rng(0))
        return a, Collector(envs, a.actor, 0, 200)

    (a, collector), (once, _) = agent(True), agent(False)
    batch = collector.steps(64)
    scaler = a.reward_scaler
    assert scaler is not None
    seen: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    expected: list[list[torch.Tensor]] = []
    rewards = once.scaled_rewards(batch)  # the same rollout through an equal, fresh scaler
    inner = a._fast_epochs if fast else a._epochs

    def spy(data, clip, n_epochs):
        v = values_of(a.value, batch.obs)  # the critic now
        seen.append((data.advantages.clone(), data.returns.clone(), data.old_log_prob.clone()))
        expected.append(flat(batch, *gae(rewards, v[:-1], v[1:], batch.terminated,
                                         batch.truncated, a.s.gamma, a.s.gae_lambda,
                                         batch.valid))[2:])
        assert n_epochs == 1
        return inner(data, clip, n_epochs)

    monkeypatch.setattr(a, "_fast_epochs" if fast else "_epochs", spy)
    metrics = a.update(batch)
    assert len(seen) == 3
    for (adv, ret, _), (adv_e, ret_e) in zip(seen, expected, strict=True):
        torch.testing.assert_close(adv, adv_e)
        torch.testing.assert_close(ret, ret_e)
    assert not torch.allclose(seen[0][0], seen[2][0])  # the critic moved, so A_t did
    for _, _, old_log_prob in seen[1:]:  # the ratio's denominator stays pi_old
        torch.testing.assert_close(old_log_prob, seen[0][2])
    adv0, ret0 = (x.double() for x in seen[0][:2])  # R - V_old = A, so EV = 1 - Var A / Var R
    assert metrics["explained_variance"] == pytest.approx(
        1.0 - float(adv0.var(unbiased=False) / ret0.var(unbiased=False)), rel=1e-4)
    assert once.reward_scaler is not None  # scaled once, not once per epoch:
    assert scaler.rms.count == once.reward_scaler.rms.count
    np.testing.assert_array_equal(scaler.returns, once.reward_scaler.returns)
