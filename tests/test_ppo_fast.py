"""The fast PPO update (hand-written backward, stacked networks) against the autograd
reference: the same loss and gradients on a minibatch, the same parameters after updates,
the same Adam, and checkpoints that do not depend on the path."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from rlfoundations.algos import ppo_fast
from rlfoundations.algos.ppo_common import RolloutTensors
from rlfoundations.algos.ppo import PPO, clipped_surrogate, clipped_value_loss
from rlfoundations.envs import make_env
from rlfoundations.nn import GaussianPolicy, ValueNetwork
from rlfoundations.rollout import Collector
from rlfoundations.settings import PPOSettings


def networks(hidden, activation, obs_dim=5, act_dim=3, seed=0):
    torch.manual_seed(seed)
    policy = GaussianPolicy(obs_dim, act_dim, hidden, activation, log_std_init=-0.5)
    value = ValueNetwork(obs_dim, hidden, activation)
    return policy, value


def minibatch(policy, b=48, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, policy.obs_dim, generator=g)
    actions = torch.randn(b, policy.act_dim, generator=g)
    with torch.no_grad():
        old_log_prob, _ = policy.log_prob_entropy(obs, actions)
    # move the old policy so that ratios fall on both sides of the clip range
    old_log_prob = old_log_prob + 0.4 * torch.randn(b, generator=g)
    adv = torch.randn(b, generator=g)
    ret = torch.randn(b, generator=g)
    old_values = ret + 0.5 * torch.randn(b, generator=g)
    return obs, actions, old_log_prob, adv, ret, old_values


@pytest.mark.parametrize("hidden,activation,clip_vf", [
    ((16, 16), "relu", None), ((16, 16), "tanh", 0.3), ((8,), "relu", 0.3),
    ((12, 10, 6), "tanh", None)])
def test_loss_and_gradient_equal_autograd(hidden, activation, clip_vf):
    policy, value = networks(hidden, activation)
    obs, actions, old_log_prob, adv, ret, old_values = minibatch(policy)
    clip, vf_coef, ent_coef = 0.2, 0.6, 0.01
    # reference: autograd through the modules, with PPO.learn's loss functions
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
    for p, g in zip(params, grads, strict=True):
        torch.testing.assert_close(by_param[id(p)], g, rtol=1e-4, atol=1e-6)
    # the critic's padded output columns get no gradient
    assert not net.g[f"w{net.depth}"][1, :, 1:].any()
    assert not net.g[f"b{net.depth}"][1, 0, 1:].any()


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


def test_adam_step_falls_back_when_the_private_kernel_fails(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no such kernel")

    monkeypatch.setattr(torch, "_fused_adam_", broken, raising=False)
    monkeypatch.setattr(ppo_fast, "_FUSED", True)
    p, g = torch.ones(4), torch.full((4,), 0.5)
    m, v, k = torch.zeros(4), torch.zeros(4), torch.zeros(())
    ppo_fast.adam_step(p, g, m, v, k, 0.1)
    assert not ppo_fast._FUSED and float(k) == 1
    torch.testing.assert_close(p, torch.full((4,), 0.9))  # the first step moves by lr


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
    for _ in range(2):  # the same batch twice: the second update starts from Adam's state
        m_ref, m_fast = ref.update(batch), fast.update(batch)
        for k in m_ref:
            assert m_fast[k] == pytest.approx(m_ref[k], rel=1e-3, abs=1e-5), k
        for p, q in zip(ref.params, fast.params, strict=True):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=2e-6)
    if overrides.get("target_kl"):
        assert m_ref["epochs_run"] < 3  # the early stop happened, on both paths alike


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
