"""The fast PPO update (hand-written backward, stacked networks) against the autograd
reference: the same loss and gradients on a minibatch, the same parameters after updates
(on every network shape the shipped presets build, with a ragged last minibatch), the same
Adam, checkpoints that do not depend on the path; what it refuses, by module type; the
reference switch; the fused-Adam fallback; the one target-KL rule."""

from __future__ import annotations

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from rlfoundations import reference
from rlfoundations.algos import ppo, ppo_fast
from rlfoundations.algos.ppo import PPO, clipped_surrogate, clipped_value_loss
from rlfoundations.algos.ppo_common import EpochStats, RolloutTensors, target_kl_exceeded
from rlfoundations.envs import make_env
from rlfoundations.nn import GaussianPolicy, ValueNetwork, mlp
from rlfoundations.rollout import Collector
from rlfoundations.settings import PPOSettings, builtin_presets
from rlfoundations.trainer import settings_for


def networks(hidden, activation, obs_dim=5, act_dim=3, seed=0):
    torch.manual_seed(seed)
    policy = GaussianPolicy(obs_dim, act_dim, hidden, activation, log_std_init=-0.5)
    value = ValueNetwork(obs_dim, hidden, activation)
    return policy, value


def minibatch(policy, b=48, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, policy.obs_dim, generator=g)
    with torch.no_grad():  # actions drawn from the policy
        actions = policy(obs) + policy.log_std.exp() * torch.randn(b, policy.act_dim,
                                                                   generator=g)
        old_log_prob, _ = policy.log_prob_entropy(obs, actions)
    # move the old policy so that ratios fall on both sides of the clip range
    old_log_prob = old_log_prob + 0.4 * torch.randn(b, generator=g)
    adv = torch.randn(b, generator=g)
    ret = torch.randn(b, generator=g)
    old_values = ret + 0.5 * torch.randn(b, generator=g)
    return obs, actions, old_log_prob, adv, ret, old_values


def assert_loss_and_gradient_equal_autograd(policy, value, clip_vf=None, b=48):
    """The fast path's loss and gradient on one minibatch against autograd through the
    modules, with PPO.learn's loss functions."""
    obs, actions, old_log_prob, adv, ret, old_values = minibatch(policy, b)
    clip, vf_coef, ent_coef = 0.2, 0.6, 0.01
    log_prob, entropy = policy.log_prob_entropy(obs, actions)
    ratio = (log_prob - old_log_prob).exp()
    assert ((ratio - 1).abs() > clip).any() and ((ratio - 1).abs() < clip).any()
    pg = clipped_surrogate(ratio, adv, clip)
    vl = clipped_value_loss(value(obs), old_values, ret, clip_vf)
    loss = pg + vf_coef * vl - ent_coef * entropy.mean()
    params = [*policy.parameters(), *value.parameters()]
    grads = torch.autograd.grad(loss, params)

    net = ppo_fast.StackedActorCritic(policy, value)
    net.load()
    fast_loss, fast_pg, fast_vl, *_ = net.loss_and_grad(
        RolloutTensors(obs, actions, old_log_prob, adv, ret, old_values), clip=clip,
        clip_vf=clip_vf, vf_coef=vf_coef, ent_coef=ent_coef)
    torch.testing.assert_close(fast_loss, loss.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_pg, pg.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_vl, vl.detach(), rtol=1e-5, atol=1e-6)
    by_param = {id(p): locate(net.g) for p, locate in net.param_locators}
    assert len(by_param) == len(params)
    for p, g in zip(params, grads, strict=True):
        torch.testing.assert_close(by_param[id(p)], g, rtol=1e-4, atol=1e-6)
    # the critic's padded output columns get no gradient
    assert not net.g[f"w{net.depth}"][1, :, 1:].any()
    assert not net.g[f"b{net.depth}"][1, 0, 1:].any()


@pytest.mark.parametrize("hidden,activation,clip_vf", [
    ((16, 16), "relu", None), ((16, 16), "tanh", 0.3), ((8,), "relu", 0.3),
    ((12, 10, 6), "tanh", None)])
def test_loss_and_gradient_equal_autograd(hidden, activation, clip_vf):
    assert_loss_and_gradient_equal_autograd(*networks(hidden, activation), clip_vf)


# ---------------------------------------------------------- what the fast path refuses
class Scaled(nn.Module):
    """A wrapper: the layer's output times 2."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, x):
        return 2.0 * self.inner(x)


class DoubledLinear(nn.Linear):
    """A Linear subclass with its own forward."""

    def forward(self, x):
        return 2.0 * super().forward(x)


class ShiftedPolicy(GaussianPolicy):
    """A GaussianPolicy subclass whose mean is not its network's output."""

    def forward(self, obs):
        return self.mean_net(obs) + 1.0


def _tanh_critic(policy, value):
    value.net = mlp([5, 16, 16, 1], "tanh")  # behind a ReLU policy


def _layernorm(policy, value):
    value.net = nn.Sequential(value.net[0], nn.LayerNorm(16), *list(value.net)[1:])


def _wrapper(policy, value):
    policy.mean_net[2] = Scaled(policy.mean_net[2])


def _wrapped_network(policy, value):
    policy.mean_net = nn.Sequential(Scaled(policy.mean_net))


def _linear_subclass(policy, value):
    old = value.net[2]
    value.net[2] = DoubledLinear(old.in_features, old.out_features)


def _no_bias(policy, value):
    policy.mean_net[0] = nn.Linear(5, 16, bias=False)


def _float64(policy, value):
    value.double()


def _extra_activation(policy, value):
    policy.mean_net.append(nn.ReLU())


def _inplace_relu(policy, value):  # the same function as nn.ReLU(): computed
    policy.mean_net[1] = nn.ReLU(inplace=True)
    value.net[3] = nn.ReLU(inplace=True)


@pytest.mark.parametrize("change,reason", [
    (_tanh_critic, "the critic's layer 1 is a Tanh, where this path computes ReLU"),
    (_layernorm, "the critic's layer 1 is a LayerNorm"),
    (_wrapper, "the policy mean's layer 2 is a Scaled"),
    (_wrapped_network, "the policy mean's layer 0 is a Scaled"),
    (_linear_subclass, "the critic's layer 2 is a DoubledLinear"),
    (_no_bias, "not a Linear layer with a bias"),
    (_float64, "not float32"),
    (_extra_activation, "does not end with a Linear"),
    (_inplace_relu, None)])
def test_the_fast_path_refuses_by_type_or_computes_right(change, reason):
    policy, value = networks((16, 16), "relu")
    change(policy, value)
    why = ppo_fast.unsupported_networks(policy, value)
    if reason is None:
        assert why is None
        assert_loss_and_gradient_equal_autograd(policy, value)
    else:
        assert why is not None and reason in why
        with pytest.raises(TypeError, match="cannot compute"):
            ppo_fast.StackedActorCritic(policy, value)


def test_a_subclassed_policy_is_refused():
    torch.manual_seed(0)
    policy = ShiftedPolicy(5, 3, (16, 16), "relu")
    why = ppo_fast.unsupported_networks(policy, ValueNetwork(5, (16, 16), "relu"))
    assert why is not None and "ShiftedPolicy is a subclass" in why


def test_ppo_with_a_tanh_critic_behind_a_relu_policy_takes_the_reference(monkeypatch):
    """The numpy actor's old bug, on the update: the critic's activation is its own modules'
    (here Tanh), whatever the policy's is (ReLU); the fast path must not run it as ReLU."""
    from rlfoundations.algos import base

    monkeypatch.setattr(base, "value_for", lambda policy, obs_dim, hidden, activation,
                        shared: ValueNetwork(obs_dim, hidden, "tanh"))
    a, _ = agent(True)
    assert a.fast is None and "Tanh, where this path computes ReLU" in a.fast_refused


# ----------------------------------------------------- every shape the presets build
# (observations, actions) of each preset's env, hardcoded so that the test needs no MuJoCo;
# test_the_dims_are_the_envs checks them where MuJoCo is installed. None: discrete actions.
PRESET_DIMS = {"CartPole-v1": None, "Pendulum-v1": (3, 1), "Ant-v5": (105, 8),
               "HalfCheetah-v5": (17, 6), "Hopper-v5": (11, 3),
               "InvertedDoublePendulum-v5": (9, 1), "InvertedPendulum-v5": (4, 1),
               "Swimmer-v5": (8, 2), "Walker2d-v5": (17, 6)}


def test_the_dims_are_the_envs():
    pytest.importorskip("mujoco")
    assert set(PRESET_DIMS) == set(builtin_presets("ppo"))
    for env_id, dims in PRESET_DIMS.items():
        env = gym.make(env_id)
        if dims is None:
            assert isinstance(env.action_space, gym.spaces.Discrete)
        else:
            assert (env.observation_space.shape, env.action_space.shape) == (
                (dims[0],), (dims[1],)), env_id
        env.close()


def preset_agent(env_id: str, fast: bool) -> PPO:
    """PPO with ``env_id``'s shipped preset (read from presets/ppo.json through the
    settings), minibatches of 32, two epochs."""
    obs_dim, act_dim = PRESET_DIMS[env_id]
    s = settings_for("ppo", env=env_id, batch_size=32, n_epochs=2, fast_update=fast)
    box = gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
    torch.manual_seed(0)
    return PPO(s, box, gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
               np.random.default_rng(0))


@pytest.mark.parametrize("env_id", sorted(builtin_presets("ppo")))
def test_every_preset_shape_equals_autograd_with_a_ragged_minibatch(env_id):
    """Each shipped preset's networks (64-64 tanh with Ant's 105 observations, 256-256 ReLU
    for HalfCheetah, ...) take the fast path, and its gradient and its epochs equal the
    reference's on 100 samples in minibatches of 32 (the last one of 4)."""
    if PRESET_DIMS[env_id] is None:
        assert "not Gaussian" in preset_agent_discrete(env_id).fast_refused
        return
    ref, fast = preset_agent(env_id, False), preset_agent(env_id, True)
    assert ref.fast is None and fast.fast is not None, fast.fast_refused
    assert_loss_and_gradient_equal_autograd(fast.policy, fast.value, b=100)
    obs, actions, old_log_prob, adv, ret, old_values = minibatch(fast.policy, b=100, seed=2)
    data = RolloutTensors(obs, actions, old_log_prob, adv, ret, old_values)
    fast.fast.load()
    s_ref = ref._epochs(data, 0.2, 2)
    s_fast = fast._fast_epochs(data, 0.2, 2)
    assert s_ref.steps == s_fast.steps == 2 * 4
    torch.testing.assert_close(s_fast.sums, s_ref.sums, rtol=1e-4, atol=1e-5)
    assert s_fast.grad_norms == pytest.approx(s_ref.grad_norms, rel=1e-4)
    for p, q in zip(ref.params, fast.params, strict=True):
        torch.testing.assert_close(q, p, rtol=1e-4, atol=2e-6)


def preset_agent_discrete(env_id: str) -> PPO:
    s = settings_for("ppo", env=env_id)
    return PPO(s, gym.spaces.Box(-1.0, 1.0, (4,), np.float32), gym.spaces.Discrete(2),
               np.random.default_rng(0))


@pytest.mark.parametrize("tanh", [False, True])
def test_activation_backward_kernels_equal_the_formula(tanh):
    torch.manual_seed(0)
    pre = torch.randn(2, 7, 5)
    pre[0, 0, 0] = 0.0  # relu's kink: autograd's convention, gradient 0 at 0
    h = pre.tanh() if tanh else pre.relu()
    dh = torch.randn(2, 7, 5)
    expected = ppo_fast.activation_backward_reference(dh, h, tanh)
    torch.testing.assert_close(ppo_fast.activation_backward(dh, h, tanh), expected)
    pre.requires_grad_(True)
    (pre.tanh() if tanh else pre.relu()).backward(dh)
    torch.testing.assert_close(pre.grad, expected)


def test_adam_step_equals_torch_adam_and_the_public_formula():
    torch.manual_seed(0)
    start = torch.randn(50)
    grads = [torch.randn(50) for _ in range(6)]
    ref = torch.nn.Parameter(start.clone())
    opt = torch.optim.Adam([ref], lr=1e-2)
    runs = {}
    for fn in (ppo_fast.adam_step, ppo_fast.adam_step_reference):
        p, m, v, k = start.clone(), torch.zeros(50), torch.zeros(50), torch.zeros(())
        for g in grads:
            fn(p, g.clone(), m, v, k, 1e-2)
        runs[fn.__name__] = (p, m, v, k)
    for g in grads:
        ref.grad = g.clone()
        opt.step()
    state = opt.state[ref]
    for p, m, v, k in runs.values():
        torch.testing.assert_close(p, ref.detach(), rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(m, state["exp_avg"])
        torch.testing.assert_close(v, state["exp_avg_sq"])
        assert float(k) == float(state["step"]) == 6


def _broken(*args, **kwargs):
    raise RuntimeError("no such kernel")


@pytest.mark.parametrize("missing", [True, False])
def test_adam_step_falls_back_once_and_says_so(monkeypatch, missing):
    """Without torch's private fused Adam (or when it refuses the call), the public formula
    runs from then on, one warning says so and the run's summary records it."""
    if missing:
        monkeypatch.delattr(torch, "_fused_adam_", raising=False)
    else:
        monkeypatch.setattr(torch, "_fused_adam_", _broken, raising=False)
    monkeypatch.setattr(ppo_fast, "_FUSED", True)
    monkeypatch.setattr(reference, "_FALLBACKS", {})
    p, g = torch.ones(4), torch.full((4,), 0.5)
    m, v, k = torch.zeros(4), torch.zeros(4), torch.zeros(())
    with pytest.warns(RuntimeWarning, match="fused Adam falls back"):
        ppo_fast.adam_step(p, g, m, v, k, 0.1)
    assert not ppo_fast._FUSED and float(k) == 1
    torch.testing.assert_close(p, torch.full((4,), 0.9))  # the first step moves by lr
    why = reference.summary()["fallbacks"]["fused Adam"]
    assert ("has no torch._fused_adam_" if missing else "refused the call") in why
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once: no second warning
        ppo_fast.adam_step(p, g, m, v, k, 0.1)
    assert float(k) == 2


def agent(fast: bool, **overrides) -> tuple[PPO, Collector]:
    s = PPOSettings(**{"env": "Pendulum-v1", "num_envs": 2, "n_steps": 64, "batch_size": 32,
                       "n_epochs": 3, "hidden": (32, 32), "vf_hidden": (32, 32),
                       "fast_update": fast, "total_timesteps": 10_000} | overrides)
    envs = make_env(s.env, s.num_envs)
    torch.manual_seed(0)
    a = PPO(s, envs.single_observation_space, envs.single_action_space,
            np.random.default_rng(0))
    return a, Collector(envs, a.actor, 0, 200)


@pytest.mark.parametrize("overrides", [
    {}, {"activation": "tanh", "clip_range_vf": 0.2, "max_grad_norm": None, "ent_coef": 0.01,
         "anneal_lr": True, "anneal_clip": True},
    {"target_kl": 0.002, "normalize_advantage": False}, {"adam_eps": 0.5},
    {"recompute_advantages": True, "normalize_reward": True},
    {"recompute_advantages": True, "target_kl": 0.002}])
def test_updates_match_the_reference_path(overrides):
    (ref, c_ref), (fast, _) = agent(False, **overrides), agent(True, **overrides)
    assert ref.fast is None and fast.fast is not None
    batch = c_ref.steps(64)  # one batch for both
    for a in (ref, fast):
        a._used_before_batch = 2000
    epochs_run = []
    for _ in range(2):  # the same batch twice: the second update starts from Adam's state
        m_ref, m_fast = ref.update(batch), fast.update(batch)
        epochs_run.append(m_ref["epochs_run"])
        for k in m_ref:
            assert m_fast[k] == pytest.approx(m_ref[k], rel=1e-3, abs=1e-5), k
        for p, q in zip(ref.params, fast.params, strict=True):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=2e-6)
    if overrides.get("target_kl"):
        assert min(epochs_run) < 3  # the early stop happened, on both paths alike


def test_checkpoint_is_the_same_on_either_path_and_resumes():
    (ref, c_ref), (fast, _) = agent(False), agent(True)
    batch = c_ref.steps(64)
    ref.update(batch)
    fast.update(batch)
    t_ref, _ = ref.state_for_checkpoint()
    t_fast, state = fast.state_for_checkpoint()
    optim = {k for k in t_ref if k.startswith("optim.")}
    assert optim and optim == {k for k in t_fast if k.startswith("optim.")}
    for key in optim:
        torch.testing.assert_close(t_fast[key], t_ref[key], rtol=1e-4, atol=1e-7)
    # a new agent resumed from the fast path's checkpoint continues exactly like it
    resumed, _ = agent(True)
    resumed.load_checkpoint(t_fast, state)
    fast.update(batch)
    resumed.update(batch)
    for p, q in zip(fast.params, resumed.params, strict=True):
        torch.testing.assert_close(q, p, rtol=0, atol=0)


@pytest.mark.parametrize("change,reason", [
    ({"vf_hidden": (16, 16)}, "different hidden sizes"),
    ({"shared_trunk": True}, "no separate critic"),
    ({"vf_lr": 5e-3}, "own learning rate"),
    ({"fast_update": False}, None)])
def test_the_reference_path_runs_where_the_fast_one_does_not_apply(change, reason):
    a, _ = agent(True, **{k: v for k, v in change.items() if k != "fast_update"})
    if reason is None:
        a, _ = agent(False)
        assert a.fast_refused is None
    else:
        assert reason in a.fast_refused
    assert a.fast is None


def test_categorical_policies_take_the_reference_path():
    s = dataclasses.replace(PPOSettings(env="CartPole-v1"), num_envs=2, n_steps=16,
                            batch_size=16)
    envs = make_env(s.env, s.num_envs)
    a = PPO(s, envs.single_observation_space, envs.single_action_space,
            np.random.default_rng(0))
    assert a.fast is None and "not Gaussian" in a.fast_refused


# ------------------------------------------------------------------ the reference switch
def test_the_reference_switch_makes_ppo_take_the_autograd_path():
    (ref, c_ref), (fast, _) = agent(False), agent(True)
    batch = c_ref.steps(64)
    with reference.reference_paths():
        for _ in range(2):
            assert ref.update(batch) == fast.update(batch)  # the same path: bit for bit
    for p, q in zip(ref.params, fast.params, strict=True):
        torch.testing.assert_close(q, p, rtol=0, atol=0)


def test_the_paths_hand_adams_state_over_when_the_switch_flips():
    """fast, reference, fast: each update continues the last one's Adam, as three
    reference updates do."""
    (ref, c_ref), (mixed, _) = agent(False), agent(True)
    batch = c_ref.steps(64)
    for forced in (False, True, False):
        ref.update(batch)
        with reference.reference_paths(forced):
            mixed.update(batch)
    mixed.state_for_checkpoint()  # the fast path's Adam state into the optimizer
    for p, q in zip(ref.params, mixed.params, strict=True):
        s_ref, s_mixed = ref.optimizer.state[p], mixed.optimizer.state[q]
        assert float(s_mixed["step"]) == float(s_ref["step"]) == 3 * 12
        torch.testing.assert_close(s_mixed["exp_avg_sq"], s_ref["exp_avg_sq"], rtol=1e-3,
                                   atol=1e-9)
        torch.testing.assert_close(q, p, rtol=1e-4, atol=2e-6)


# ------------------------------------------------------------------- the target-KL rule
def test_target_kl_exceeded_is_approx_kl_above_one_and_a_half_target():
    assert target_kl_exceeded(torch.tensor(0.0151), 0.01)
    assert not target_kl_exceeded(torch.tensor(0.015), 0.01)  # strictly above
    assert not target_kl_exceeded(torch.tensor(1e9), None)  # None: never


@pytest.mark.parametrize("fast", [False, True])
def test_the_stopping_step_is_taken_then_no_more(fast, monkeypatch):
    """Both paths ask the one rule after each step; when it says stop (here at the 5th call,
    the first minibatch of the second epoch), that step has been taken (Adam's count is 5)
    and no other is, in this epoch or a later one."""
    a, _ = agent(fast, n_epochs=3)
    calls = []

    def stop_at_five(approx_kl, target_kl):
        calls.append(float(approx_kl))
        return len(calls) == 5

    monkeypatch.setattr(ppo_fast if fast else ppo, "target_kl_exceeded", stop_at_five)
    data = RolloutTensors(*minibatch(a.policy, b=100))
    if fast:
        a.fast.load()
        stats = a._fast_epochs(data, 0.2, 3)
        taken = float(a.fast.step_count)
    else:
        stats = a._epochs(data, 0.2, 3)
        taken = float(a.optimizer.state[a.params[0]]["step"])
    assert (stats.steps, stats.stopped, len(calls), taken) == (5, True, 5, 5)
    assert stats.sums[4] == pytest.approx(sum(calls), rel=1e-5)  # its KL counts


@pytest.mark.parametrize("fast", [False, True])
def test_a_stop_on_an_epochs_last_minibatch_ends_the_update_with_recomputed_advantages(
        fast, monkeypatch):
    """recompute_advantages runs one pass at a time; a stop on the last minibatch of the
    first pass (the 4th step of 4) ends the update there, as it does without it."""
    a, collector = agent(fast, n_epochs=3, recompute_advantages=True, target_kl=0.01)
    batch = collector.steps(64)  # 128 transitions: 4 minibatches of 32 a pass
    calls = []

    def stop_at_four(approx_kl, target_kl):
        calls.append(1)
        return len(calls) == 4

    monkeypatch.setattr(ppo_fast if fast else ppo, "target_kl_exceeded", stop_at_four)
    a._used_before_batch = 2000
    metrics = a.update(batch)
    assert (len(calls), metrics["epochs_run"]) == (4, 1.0)


def test_epoch_stats_add_up():
    a = EpochStats(torch.ones(6), 1.5, 3, False)
    b = EpochStats(torch.full((6,), 2.0), 0.5, 1, True)
    total = EpochStats() + a + b
    assert total.sums.tolist() == [3.0] * 6
    assert (total.grad_norms, total.steps, total.stopped) == (2.0, 4, True)


# --------------------------------------------------------------- flush-denormal flag
def _flushing() -> bool:
    return float(torch.tensor([1e-39]) * 1.0) == 0.0


def test_the_flush_denormal_flag_is_off_after_the_update_even_on_an_exception(monkeypatch):
    if not torch.set_flush_denormal(False) or _flushing():
        pytest.skip("this CPU does not flush denormals")
    a, _ = agent(True)
    seen = []

    def failing(*args, **kwargs):
        seen.append(_flushing())
        raise RuntimeError("boom")

    monkeypatch.setattr(ppo_fast, "ppo_epochs", failing)
    data = RolloutTensors(*minibatch(a.policy, b=64))
    with pytest.raises(RuntimeError, match="boom"):
        a._fast_epochs(data, 0.2, 1)
    assert seen == [True] and not _flushing()
