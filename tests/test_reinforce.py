import copy

import numpy as np
import pytest
import torch

from rlfoundations import train
from rlfoundations.algos.reinforce import Reinforce
from rlfoundations.envs import make_env
from rlfoundations.rollout import Collector
from rlfoundations.trainer import settings_for


def make_agent(**kw):
    s = settings_for("reinforce", **kw)
    envs = make_env(s.env, s.num_envs)
    torch.manual_seed(s.seed)
    agent = Reinforce(s, envs.single_observation_space, envs.single_action_space,
                      np.random.default_rng(s.seed))
    return agent, Collector(envs, agent.actor, s.seed, 500)


def lesson_gradient(policy, obs, actions, rewards, gamma, normalize):
    """The lesson's loss, step by step with torch.distributions, and its gradient."""
    log_probs = [policy.distribution(torch.from_numpy(o)).log_prob(torch.tensor(a))
                 for o, a in zip(obs, actions, strict=True)]
    returns, G = [], 0.0
    for r in reversed(rewards):
        G = r + gamma * G
        returns.insert(0, G)
    returns = torch.tensor(returns)
    if normalize:
        returns = (returns - returns.mean()) / (returns.std() + 1e-8)
    loss = -sum(lp * g for lp, g in zip(log_probs, returns, strict=True))
    policy.zero_grad()
    loss.backward()
    return [p.grad.clone() for p in policy.parameters()]


@pytest.mark.parametrize("normalize", [True, False])
def test_update_gradient_is_the_lessons(normalize):
    agent, collector = make_agent(seed=3, normalize_returns=normalize)
    start = copy.deepcopy(agent.policy)
    batch = collector.episodes()
    n = batch.num_steps
    agent.update(batch)
    ours = [p.grad.clone() for p in agent.policy.parameters()]
    ref = lesson_gradient(start, batch.obs[:n, 0], batch.actions[:n, 0],
                          batch.rewards[:n, 0].astype(float), 0.99, normalize)
    for g, r in zip(ours, ref, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)


def test_sum_reduction_averages_episodes():
    # Two episodes in one update with "sum": the mean of the two lesson losses' gradients
    agent, collector = make_agent(seed=1, num_envs=2, episodes_per_update=2,
                                  normalize_returns=False)
    start = copy.deepcopy(agent.policy)
    batch = collector.episodes()
    agent.update(batch)
    ours = [p.grad.clone() for p in agent.policy.parameters()]
    refs = []
    for i in range(2):
        n = int(batch.valid[:, i].sum())
        refs.append(lesson_gradient(start, batch.obs[:n, i], batch.actions[:n, i],
                                    batch.rewards[:n, i].astype(float), 0.99, False))
    for g, r0, r1 in zip(ours, *refs, strict=True):
        torch.testing.assert_close(g, (r0 + r1) / 2, rtol=1e-4, atol=1e-5)


def test_value_baseline_weights_are_return_minus_value():
    agent, collector = make_agent(seed=0, baseline="value", normalize_returns=False)
    start, value = copy.deepcopy(agent.policy), copy.deepcopy(agent.value)
    batch = collector.episodes()
    n = batch.num_steps
    metrics = agent.update(batch)
    assert np.isfinite(metrics["value_loss"])
    ours = [p.grad.clone() for p in agent.policy.parameters()]
    obs = torch.from_numpy(batch.obs[:n, 0])
    with torch.no_grad():
        v = value(obs).double().numpy()
    G = np.cumsum((0.99 ** np.arange(n) * batch.rewards[:n, 0])[::-1])[::-1] / 0.99 ** np.arange(n)
    if batch.truncated[n - 1, 0]:  # a truncated episode bootstraps from V(final obs)
        with torch.no_grad():
            G = G + 0.99 ** (n - np.arange(n)) * value(torch.from_numpy(batch.obs[n:n + 1, 0]))
    log_probs = start.log_prob_entropy(obs, torch.from_numpy(batch.actions[:n, 0]))[0]
    loss = -(log_probs * torch.tensor(G - v, dtype=torch.float32)).sum()
    start.zero_grad()
    loss.backward()
    for g, p in zip(ours, start.parameters(), strict=True):
        torch.testing.assert_close(g, p.grad, rtol=1e-4, atol=1e-5)
    # and the value network moved towards the returns
    with torch.no_grad():
        before = ((value(obs).double().numpy() - G) ** 2).mean()
        after = ((agent.value(obs).double().numpy() - G) ** 2).mean()
    assert after < before


def test_same_seed_same_returns(tmp_path):
    from rlfoundations.runs import read_progress

    def returns(seed, name):
        train("reinforce", seed=seed, episodes=15, quiet=True, eval_every=0,
              run_dir=str(tmp_path / name))
        return [r["return"] for r in read_progress(tmp_path / name, kind="episode")]

    a, b, c = returns(7, "a"), returns(7, "b"), returns(8, "c")
    assert len(a) == 15 and a == b
    assert a != c


def test_cartpole_reaches_475_within_budget():
    """A learning test: the lesson's REINFORCE (1 env, 1 episode per update) must solve
    CartPole-v1 (20-episode deterministic evaluation >= 475) within 800 episodes."""
    result = train("reinforce", env="CartPole-v1", seed=0, episodes=800, eval_every=2000,
                   stop_when_solved=True, save=False, quiet=True)
    assert result["solved"], result
    assert result["final_eval_mean"] >= 475


@pytest.mark.parametrize("bad, match", [
    ({"lr": 0.0}, "'lr': input should be greater than 0"),
    ({"lr": -1e-3}, "'lr': input should be greater than 0"),
    ({"gamma": 1.5}, "'gamma': input should be less than or equal to 1"),
    ({"gamma": -0.1}, "'gamma': input should be greater than or equal to 0"),
    ({"episodes": 0}, "'episodes': input should be greater than or equal to 1"),
    ({"seed": -1}, "'seed': input should be greater than or equal to 0"),
    ({"seed": 10**20}, "'seed': input should be less than 2147483648"),
    ({"num_envs": 2, "episodes_per_update": 3}, "must be a positive multiple of num_envs"),
    ({"env": "NoSuchEnv-v0"}, "unknown environment 'NoSuchEnv-v0'"),
])
def test_bad_settings_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        train("reinforce", save=False, quiet=True, **bad)


def test_unknown_setting_and_wrong_type():
    with pytest.raises(ValueError, match="unknown setting 'episods'"):
        train("reinforce", episods=3)
    with pytest.raises(TypeError, match="setting 'episodes': input should be a valid integer"):
        train("reinforce", episodes="many")
    with pytest.raises(ValueError, match="unknown algorithm 'sarsa'"):
        train("sarsa")
