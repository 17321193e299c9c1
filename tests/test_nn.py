import gymnasium as gym
import numpy as np
import pytest
import torch

from rlfoundations.nn import (
    CategoricalPolicy,
    GaussianPolicy,
    NumpyActor,
    ValueNetwork,
    make_policy,
)

BOX4 = gym.spaces.Box(-1, 1, (4,), np.float32)


def test_gaussian_log_prob_matches_torch_normal():
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, hidden=(8,))
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([0.3, -0.7]))
    obs, actions = torch.randn(5, 3), torch.randn(5, 2)
    log_prob, entropy = policy.log_prob_entropy(obs, actions)
    ref = torch.distributions.Normal(policy(obs), policy.log_std.exp())
    torch.testing.assert_close(log_prob, ref.log_prob(actions).sum(-1))
    torch.testing.assert_close(entropy, ref.entropy().sum(-1))


def test_gaussian_log_prob_analytic_value():
    # mean 0 (zero weights), sigma 1, a = 1: log N(1; 0, 1) = -0.5 - 0.5 log(2 pi)
    policy = GaussianPolicy(1, 1, hidden=(4,))
    for p in policy.mean_net.parameters():
        torch.nn.init.zeros_(p)
    lp, _ = policy.log_prob_entropy(torch.zeros(1, 1), torch.ones(1, 1))
    assert lp.item() == pytest.approx(-0.5 - 0.5 * np.log(2 * np.pi))


def test_categorical_log_prob_matches_torch():
    torch.manual_seed(0)
    policy = CategoricalPolicy(4, 3)
    obs, actions = torch.randn(6, 4), torch.randint(0, 3, (6,))
    log_prob, entropy = policy.log_prob_entropy(obs, actions)
    ref = policy.distribution(obs)
    torch.testing.assert_close(log_prob, ref.log_prob(actions))
    torch.testing.assert_close(entropy, ref.entropy())


def test_lesson_network_shape():
    policy = CategoricalPolicy(4, 2)
    linears = [m for m in policy.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 64), (64, 64), (64, 2)]
    assert ValueNetwork(4)(torch.zeros(7, 4)).shape == (7,)


@pytest.mark.parametrize("policy", [CategoricalPolicy(4, 2), GaussianPolicy(4, 1),
                                    CategoricalPolicy(4, 3, activation="tanh")])
def test_numpy_actor_forward_equals_torch_and_tracks_updates(policy):
    actor = NumpyActor(policy, np.random.default_rng(0), gym.spaces.Box(-2, 2, (1,)))
    obs = np.random.default_rng(1).normal(size=(9, 4)).astype(np.float32)
    with torch.no_grad():
        np.testing.assert_allclose(actor.forward(obs), policy(torch.from_numpy(obs)).numpy(),
                                   rtol=1e-5, atol=1e-6)
        for p in policy.parameters():
            p.add_(0.1)  # an in-place optimizer step: the numpy views must see it
        np.testing.assert_allclose(actor.forward(obs), policy(torch.from_numpy(obs)).numpy(),
                                   rtol=1e-5, atol=1e-6)


def test_gumbel_sampling_follows_softmax():
    policy = CategoricalPolicy(1, 3, hidden=(2,))
    with torch.no_grad():
        for p in policy.net.parameters():
            p.zero_()
        policy.net[-1].bias.copy_(torch.tensor([0.0, 1.0, 2.0]))
    actor = NumpyActor(policy, np.random.default_rng(0))
    obs = np.zeros((1000, 1), np.float32)
    counts = np.bincount(np.concatenate([actor.act(obs)[0] for _ in range(50)]), minlength=3)
    p = np.exp([0.0, 1.0, 2.0]) / np.exp([0.0, 1.0, 2.0]).sum()
    n = counts.sum()
    # each frequency within 5 standard errors of its probability
    assert np.all(np.abs(counts / n - p) < 5 * np.sqrt(p * (1 - p) / n))
    assert (actor.act(obs[:3], deterministic=True)[0] == 2).all()


def test_gaussian_actor_clips_for_env_but_keeps_sample():
    policy = GaussianPolicy(2, 1, log_std_init=1.0)
    space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    actor = NumpyActor(policy, np.random.default_rng(0), space)
    a, env_a = actor.act(np.zeros((500, 2), np.float32))
    assert np.abs(a).max() > 2.0  # sigma = e: some samples fall outside the bounds
    assert env_a.min() >= -2.0 and env_a.max() <= 2.0
    inside = np.abs(a) <= 2.0
    np.testing.assert_array_equal(a[inside], env_a[inside])


def test_make_policy_fits_action_space():
    assert isinstance(make_policy(BOX4, gym.spaces.Discrete(2)), CategoricalPolicy)
    gauss = make_policy(BOX4, gym.spaces.Box(-1, 1, (3,)))
    assert isinstance(gauss, GaussianPolicy) and gauss.act_dim == 3
    assert [m.out_features for m in gauss.mean_net if isinstance(m, torch.nn.Linear)] == [64, 3]


def test_make_policy_errors():
    with pytest.raises(TypeError, match="gaussian policy does not fit"):
        make_policy(BOX4, gym.spaces.Discrete(2), kind="gaussian")
    with pytest.raises(TypeError, match="categorical policy does not fit"):
        make_policy(BOX4, gym.spaces.Box(-1, 1, (1,)), kind="categorical")
    with pytest.raises(TypeError, match="MultiDiscrete.*not supported"):
        make_policy(BOX4, gym.spaces.MultiDiscrete([2, 3]))
    with pytest.raises(TypeError, match="flat Box"):
        make_policy(gym.spaces.Dict({"x": BOX4}), gym.spaces.Discrete(2))
    with pytest.raises(ValueError, match="activation must be one of"):
        make_policy(BOX4, gym.spaces.Discrete(2), activation="gelu")
