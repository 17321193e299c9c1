"""Where a Zoo-size PPO update spends its time, and what makes it faster.

    python benchmarks/ppo_update.py [--repeats 7] [--updates 1] [--no-sb3] [--no-compile]
                                    [--denormals 10] [--train-updates 4] [--clock cpu|wall]

The RL Zoo's HalfCheetah settings: one env, n_steps 512, minibatch 64, 20 epochs, so one
update is 160 gradient steps through two 256-256 ReLU MLPs (policy mean and value), with
log_std_init -2, clip 0.1, vf_coef 0.58, ent_coef 4e-4, max_grad_norm 0.8, Adam. A fake
rollout of 512 transitions with HalfCheetah's shapes (17 obs, 6 actions) stands in for the
env: the update's cost does not depend on the values, except through denormal floats, which
are counted separately on real HalfCheetah-v5 data (``--denormals``).

Sections printed, each a table of medians over ``--repeats`` (systems interleaved in a fresh
random order each repeat, so the machine's noise falls on all of them alike):

1. the plain path (``plain_update``, re-typed from src/rlfoundations/algos/ppo.py as of
   main 12ac803: fancy indexing per minibatch, autograd, clip_grad_norm_, fused Adam),
   broken into indexing, forward, backward, clipping, optimizer step and metrics;
2. each candidate speed-up alone on top of the plain path, then combined (``FastPPO``), and
   the hand-written backward over stacked networks and a flat buffer (``ManualPPO``, now
   an adapter over the shipped ``rlfoundations.algos.ppo_fast``);
3. torch threads 1 vs 2; torch.compile (compile time and gain);
4. Stable-Baselines3's own ``PPO.train()`` on the same shapes, time per gradient step;
5. denormal floats counted in real HalfCheetah-v5 training;
6. end to end: Zoo-settings training on the real env (collection included), ours and SB3's
   ``learn()`` side by side.

First, always, an equivalence check: every fast variant gives the plain path's loss and
gradients (float tolerance) on the same minibatch, and the same parameters after an update;
a mismatch stops the run. Times are this thread's CPU time unless ``--clock wall`` (see
CLOCK below). ``FastPPO``'s variants are prototypes kept here; the hand-written backward
is the one the trainer runs (``fast_update``, on by default).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from types import SimpleNamespace

import _path  # noqa: F401  (before any import of mujoco: benchmarks/mujoco.py would shadow it)
import numpy as np
import torch
from torch import nn

from rlfoundations.algos import ppo_fast
from rlfoundations.algos.ppo_common import RolloutTensors
from rlfoundations.nn import GaussianPolicy, ValueNetwork

OBS_DIM, ACT_DIM, N_STEPS = 17, 6, 512
LOG_2PI = math.log(2.0 * math.pi)
FLT_MIN = float(torch.finfo(torch.float32).tiny)  # smallest normal float32, 1.18e-38

# The clock: CPU time of this thread by default. Everything timed here runs on one thread
# (torch.set_num_threads(1), MuJoCo and SB3 in-process), and on the shared 2-core machine
# (load average 4 to 6 while this was written) wall time moved 3 to 6x from one minute to
# the next while CPU time stayed within about 20%. --clock wall gives wall time; the
# 2-thread rows always use it (the second thread's time is not this thread's).
CLOCK = time.thread_time


@dataclass(frozen=True)
class Zoo:
    """rl-baselines3-zoo hyperparams/ppo.yml, HalfCheetah-v3 (Hopper-v3: batch 32, 5 epochs)."""

    batch_size: int = 64
    n_epochs: int = 20
    clip_range: float = 0.1
    vf_coef: float = 0.58096
    ent_coef: float = 0.000401762
    max_grad_norm: float = 0.8
    lr: float = 2.0633e-05
    hidden: tuple[int, ...] = (256, 256)
    log_std_init: float = -2.0
    gamma: float = 0.98
    gae_lambda: float = 0.92
    env_id: str = "HalfCheetah-v5"
    obs_dim: int = OBS_DIM
    act_dim: int = ACT_DIM

    @property
    def steps_per_update(self) -> int:
        return self.n_epochs * -(-N_STEPS // self.batch_size)


HALFCHEETAH = Zoo()
HOPPER = Zoo(batch_size=32, n_epochs=5, clip_range=0.2, vf_coef=0.835671,
             ent_coef=0.00229519, max_grad_norm=0.7, lr=9.80828e-05, gamma=0.999,
             gae_lambda=0.99, env_id="Hopper-v5", obs_dim=11, act_dim=3)


# --------------------------------------------------------------------------- the models


def make_models(seed: int, cfg: Zoo = HALFCHEETAH) -> tuple[GaussianPolicy, ValueNetwork]:
    torch.manual_seed(seed)
    policy = GaussianPolicy(cfg.obs_dim, cfg.act_dim, cfg.hidden, "relu",
                            log_std_init=cfg.log_std_init)
    value = ValueNetwork(cfg.obs_dim, cfg.hidden, "relu")
    return policy, value


def fake_rollout(policy: GaussianPolicy, seed: int, m: int = N_STEPS):
    """obs (M, 17) as a normalizer would give them, actions sampled from the policy, GAE-like
    advantages and returns (M,), float32."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(m, policy.obs_dim, generator=g)
    with torch.no_grad():
        actions = policy(obs) + policy.log_std.exp() * torch.randn(m, policy.act_dim, generator=g)
    advantages = torch.randn(m, generator=g)
    returns = torch.randn(m, generator=g) * 2.0
    return obs, actions, advantages, returns


def clone_models(policy, value, cfg: Zoo = HALFCHEETAH):
    p2, v2 = make_models(0, cfg)
    p2.load_state_dict(policy.state_dict())
    v2.load_state_dict(value.state_dict())
    return p2, v2


# --------------------------------------------------------------------------- the plain path


class Phases:
    """Accumulated seconds per phase of a gradient step."""

    NAMES = ("indexing", "forward", "backward", "clip", "optimizer", "metrics")

    def __init__(self):
        self.s = dict.fromkeys(self.NAMES, 0.0)
        self.steps = 0


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(x - mean) / (std + eps), std unbiased: rlfoundations.advantages.normalize."""
    return (x - x.mean()) / (x.std() + eps)


def plain_update(policy, value, optimizer, params, data, cfg: Zoo, gen: torch.Generator,
                 phases: Phases | None = None) -> dict[str, float]:
    """One PPO update as src/rlfoundations/algos/ppo.py does it (re-typed, so this benchmark
    outlives the refactor):

        r_t = exp(log pi(a_t|s_t) - log pi_old(a_t|s_t))
        L = -mean min(r A, clip(r, 1 - eps, 1 + eps) A) + vf_coef mean (V - R)^2 - ent_coef H
    """
    obs, actions, advantages, returns = data
    clock = CLOCK
    with torch.no_grad():
        old_log_prob, _ = policy.log_prob_entropy(obs, actions)
    m = len(obs)
    sums = torch.zeros(6)
    norms = 0.0
    for _ in range(cfg.n_epochs):
        perm = torch.randperm(m, generator=gen)
        for start in range(0, m, cfg.batch_size):
            t0 = clock()
            idx = perm[start:start + cfg.batch_size]
            o, a, olp = obs[idx], actions[idx], old_log_prob[idx]
            adv, ret = advantages[idx], returns[idx]
            t1 = clock()
            log_prob, entropy = policy.log_prob_entropy(o, a)
            log_ratio = log_prob - olp
            ratio = log_ratio.exp()
            mb_adv = normalize(adv)
            unclipped = ratio * mb_adv
            clipped = torch.clamp(ratio, 1.0 - cfg.clip_range, 1.0 + cfg.clip_range) * mb_adv
            pg_loss = -torch.min(unclipped, clipped).mean()
            v = value(o)
            value_loss = (v - ret).pow(2).mean()
            entropy = entropy.mean()
            loss = pg_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
            t2 = clock()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            t3 = clock()
            norms += float(torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm))
            t4 = clock()
            optimizer.step()
            t5 = clock()
            with torch.no_grad():
                approx_kl = ((ratio - 1.0) - log_ratio).mean()
                clip_fraction = ((ratio - 1.0).abs() > cfg.clip_range).float().mean()
                sums += torch.stack([loss, pg_loss, value_loss, entropy, approx_kl,
                                     clip_fraction])
            t6 = clock()
            if phases is not None:
                for name, dt in zip(Phases.NAMES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4,
                                                   t6 - t5), strict=True):
                    phases.s[name] += dt
                phases.steps += 1
    steps = cfg.n_epochs * -(-m // cfg.batch_size)
    return {"loss": float(sums[0]) / steps, "grad_norm": norms / steps}


def adam(params, lr, kind: str = "fused"):
    if kind == "fused":
        return torch.optim.Adam(params, lr=lr, fused=True)
    if kind == "foreach":
        return torch.optim.Adam(params, lr=lr, foreach=True)
    return torch.optim.Adam(params, lr=lr, foreach=False)


# --------------------------------------------------------------------------- the fast path


class FusedActorCritic(nn.Module):
    """The policy mean mu_theta(s) and the value V_phi(s), two MLPs with equal hidden sizes,
    evaluated in 3 + (L - 1) kernels instead of 2 (L + 1):

        h_1 = relu(s [W_1^mu | W_1^V] + [b_1^mu | b_1^V])         one (B, 2 H) matmul
        h_k = relu(bmm(h_{k-1}, stack(W_k^mu, W_k^V)) + b_k)     (2, B, H), k = 2..L
        mu  = h_L^mu W_out^mu + b_out^mu,   V = h_L^V W_out^V + b_out^V

    The same maths as the two separate networks: the stacked tensors hold exactly their
    weights (``from_separate``), Adam is elementwise and the global gradient norm sums the
    same squares, so training is identical up to float rounding.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        if len(set(hidden)) != 1:
            raise ValueError(f"fused networks need equal hidden sizes, got {hidden}")
        h, n = hidden[0], len(hidden)
        self.h = h
        self.w_in = nn.Parameter(torch.empty(obs_dim, 2 * h))
        self.b_in = nn.Parameter(torch.empty(2 * h))
        self.w_hidden = nn.ParameterList([nn.Parameter(torch.empty(2, h, h)) for _ in range(n - 1)])
        self.b_hidden = nn.ParameterList([nn.Parameter(torch.empty(2, 1, h)) for _ in range(n - 1)])
        self.w_mu = nn.Parameter(torch.empty(h, act_dim))
        self.b_mu = nn.Parameter(torch.empty(act_dim))
        self.w_v = nn.Parameter(torch.empty(h, 1))
        self.b_v = nn.Parameter(torch.empty(1))
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    @classmethod
    def from_separate(cls, policy: GaussianPolicy, value: ValueNetwork) -> FusedActorCritic:
        pl = [m for m in policy.mean_net if isinstance(m, nn.Linear)]
        vl = [m for m in value.net if isinstance(m, nn.Linear)]
        hidden = tuple(m.out_features for m in pl[:-1])
        f = cls(policy.obs_dim, policy.act_dim, hidden)
        with torch.no_grad():
            f.w_in.copy_(torch.cat([pl[0].weight.T, vl[0].weight.T], 1))
            f.b_in.copy_(torch.cat([pl[0].bias, vl[0].bias]))
            for k in range(len(hidden) - 1):
                f.w_hidden[k].copy_(torch.stack([pl[k + 1].weight.T, vl[k + 1].weight.T]))
                f.b_hidden[k].copy_(torch.stack([pl[k + 1].bias, vl[k + 1].bias])[:, None])
            f.w_mu.copy_(pl[-1].weight.T)
            f.b_mu.copy_(pl[-1].bias)
            f.w_v.copy_(vl[-1].weight.T)
            f.b_v.copy_(vl[-1].bias)
            f.log_std.copy_(policy.log_std)
        return f

    def separate(self, get: Callable[[nn.Parameter], torch.Tensor]) -> list[torch.Tensor]:
        """``get(parameter)`` (its .grad, or itself) cut back into the separate networks'
        order and shapes: [*policy.parameters(), *value.parameters()] (GaussianPolicy lists
        its own log_std first, then mean_net's weights and biases)."""
        h = self.h
        w_in, b_in = get(self.w_in), get(self.b_in)
        pol, val = [w_in[:, :h].T, b_in[:h]], [w_in[:, h:].T, b_in[h:]]
        for w, b in zip(self.w_hidden, self.b_hidden, strict=True):
            gw, gb = get(w), get(b)
            pol += [gw[0].T, gb[0, 0]]
            val += [gw[1].T, gb[1, 0]]
        pol += [get(self.w_mu).T, get(self.b_mu)]
        val += [get(self.w_v).T, get(self.b_v)]
        return [get(self.log_std), *pol, *val]

    def policy_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(W (in, out), b) of the policy mean, views of the parameters (for acting)."""
        h = self.h
        layers = [(self.w_in[:, :h], self.b_in[:h])]
        layers += [(w[0], b[0, 0]) for w, b in zip(self.w_hidden, self.b_hidden, strict=True)]
        return [*layers, (self.w_mu, self.b_mu)]

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.relu(torch.addmm(self.b_in, obs, self.w_in))          # (B, 2H)
        h = h.view(-1, 2, self.h).transpose(0, 1)                       # (2, B, H)
        for w, b in zip(self.w_hidden, self.b_hidden, strict=True):
            h = torch.relu(torch.baddbmm(b, h, w))
        mean = torch.addmm(self.b_mu, h[0], self.w_mu)
        v = torch.addmm(self.b_v, h[1], self.w_v).squeeze(-1)
        return mean, v


@dataclass(frozen=True)
class Options:
    """The candidate speed-ups; all False/plain is the plain path's maths and (nearly) code."""

    adam: str = "fused"            # fused | foreach | loop
    manual_clip: bool = False      # global-norm clip with _foreach ops, no host sync
    slice_minibatches: bool = False  # one gather per epoch, contiguous slices after
    inference_mode: bool = False   # torch.inference_mode for old log-probs
    fused_net: bool = False        # FusedActorCritic: 2 MLPs in fewer kernels
    lazy_metrics: bool = False     # metrics as tensors, one .item() per update
    compile: bool = False          # torch.compile the loss


PLAIN_OPTS = Options()
ALL_FAST = Options(manual_clip=True, slice_minibatches=True, inference_mode=True,
                   fused_net=True, lazy_metrics=True)


def clip_grad_norm(grads: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """g <- g min(1, max_norm / (||g||_2 + 1e-6)), ||g||_2 over all gradients at once;
    torch's clip_grad_norm_ maths without its per-call grouping and with no host sync."""
    norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    coef = torch.clamp(max_norm / (norm + 1e-6), max=1.0)
    torch._foreach_mul_(grads, coef)
    return norm


class FastPPO:
    """The PPO update of ``plain_update`` with ``Options`` switched on."""

    def __init__(self, policy: GaussianPolicy, value: ValueNetwork, cfg: Zoo, opts: Options):
        self.cfg, self.opts = cfg, opts
        if opts.fused_net:
            self.net = FusedActorCritic.from_separate(policy, value)
            self.params = list(self.net.parameters())
        else:
            self.policy, self.value = policy, value
            self.params = [*policy.parameters(), *value.parameters()]
        self.optimizer = adam(self.params, cfg.lr, opts.adam)
        self.loss_fn = self._loss
        if opts.compile:
            self.loss_fn = torch.compile(self._loss, dynamic=False, fullgraph=False)

    def heads(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """mu (B, act), log_std (act,), V (B,)."""
        if self.opts.fused_net:
            mean, v = self.net(obs)
            return mean, self.net.log_std, v
        return self.policy(obs), self.policy.log_std, self.value(obs)

    @staticmethod
    def log_prob(mean, log_std, actions):
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std - 0.5 * LOG_2PI).sum(-1)

    def _loss(self, o, a, olp, adv, ret):
        cfg = self.cfg
        mean, log_std, v = self.heads(o)
        log_ratio = self.log_prob(mean, log_std, a) - olp
        ratio = log_ratio.exp()
        mb_adv = normalize(adv)
        unclipped = ratio * mb_adv
        clipped = torch.clamp(ratio, 1.0 - cfg.clip_range, 1.0 + cfg.clip_range) * mb_adv
        pg_loss = -torch.min(unclipped, clipped).mean()
        value_loss = (v - ret).pow(2).mean()
        entropy = (log_std + 0.5 * (1.0 + LOG_2PI)).sum()  # the same for every state
        loss = pg_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
        return loss, pg_loss, value_loss, entropy, log_ratio, ratio

    def old_log_prob(self, obs, actions):
        ctx = torch.inference_mode() if self.opts.inference_mode else torch.no_grad()
        with ctx:
            mean, log_std, _ = self.heads(obs)
            lp = self.log_prob(mean, log_std, actions)
        return lp.clone() if self.opts.inference_mode else lp

    def update(self, data, gen: torch.Generator) -> dict[str, float]:
        cfg, opts = self.cfg, self.opts
        obs, actions, advantages, returns = data
        old_log_prob = self.old_log_prob(obs, actions)
        m = len(obs)
        if opts.slice_minibatches:
            # one (M, 17 + 6 + 3) table: one gather per epoch, then views
            table = torch.cat([obs, actions, old_log_prob[:, None], advantages[:, None],
                               returns[:, None]], 1)
            d_o, d_a = obs.shape[1], actions.shape[1]
        sums = torch.zeros(6)
        norms = torch.zeros(())
        fnorm = 0.0
        for _ in range(cfg.n_epochs):
            perm = torch.randperm(m, generator=gen)
            if opts.slice_minibatches:
                shuffled = table[perm]
            for start in range(0, m, cfg.batch_size):
                if opts.slice_minibatches:
                    rows = shuffled[start:start + cfg.batch_size]
                    o, a = rows[:, :d_o], rows[:, d_o:d_o + d_a]
                    olp, adv, ret = rows[:, -3], rows[:, -2], rows[:, -1]
                else:
                    idx = perm[start:start + cfg.batch_size]
                    o, a, olp = obs[idx], actions[idx], old_log_prob[idx]
                    adv, ret = advantages[idx], returns[idx]
                loss, pg_loss, value_loss, entropy, log_ratio, ratio = self.loss_fn(
                    o, a, olp, adv, ret)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if opts.manual_clip:
                    norm = clip_grad_norm([p.grad for p in self.params], cfg.max_grad_norm)
                else:
                    norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    approx_kl = ((ratio - 1.0) - log_ratio).mean()
                    clip_fraction = ((ratio - 1.0).abs() > cfg.clip_range).float().mean()
                    sums += torch.stack([loss, pg_loss, value_loss, entropy, approx_kl,
                                         clip_fraction])
                    if opts.lazy_metrics:
                        norms += norm
                    else:
                        fnorm += float(norm)
        steps = cfg.n_epochs * -(-m // cfg.batch_size)
        gn = float(norms) if opts.lazy_metrics else fnorm
        return {"loss": float(sums[0]) / steps, "grad_norm": gn / steps}


class ManualPPO:
    """The shipped fast path (``rlfoundations.algos.ppo_fast``: the hand-written backward over
    the stacked policy mean and critic, one flat buffer, Adam's fused kernel) behind this
    benchmark's interface. It began here as a prototype; src holds the one copy now, so the
    benchmark measures what the trainer runs. The equations are in ppo_fast's docstring."""

    def __init__(self, policy: GaussianPolicy, value: ValueNetwork, cfg: Zoo):
        self.cfg = cfg
        self.net = ppo_fast.StackedActorCritic(policy, value)
        self.net.load()
        self.p, self.g = self.net.p, self.net.g
        self.params = [self.net.flat]
        self.settings = SimpleNamespace(
            n_epochs=cfg.n_epochs, batch_size=cfg.batch_size, normalize_advantage=True,
            max_grad_norm=cfg.max_grad_norm, clip_range_vf=None, vf_coef=cfg.vf_coef,
            ent_coef=cfg.ent_coef, target_kl=None, adam_eps=1e-8)

    def separate(self, which: str = "p") -> list[torch.Tensor]:
        """Parameters ("p") or gradients ("g") in [*policy.parameters(),
        *value.parameters()] order and shapes."""
        d = self.p if which == "p" else self.g
        return [locate(d) for _, locate in self.net.param_locators]

    def policy_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [(self.p[f"w{k}"][0], self.p[f"b{k}"][0, 0]) for k in (1, 2, 3)]

    @torch.no_grad()
    def values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net.forward(obs)[-1][1, :, 0]

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net.log_prob(obs, actions)

    def loss_and_grad(self, o, a, olp, adv, ret):
        cfg = self.cfg
        return self.net.loss_and_grad(RolloutTensors(o, a, olp, normalize(adv), ret, ret),
                                      clip=cfg.clip_range, clip_vf=None, vf_coef=cfg.vf_coef,
                                      ent_coef=cfg.ent_coef)

    def update(self, data, gen: torch.Generator) -> dict[str, float]:
        obs, actions, advantages, returns = data
        data = RolloutTensors(obs, actions, self.net.log_prob(obs, actions), advantages,
                              returns, returns)
        stats = ppo_fast.ppo_epochs(self.net, data, self.settings, self.cfg.clip_range,
                                    self.cfg.lr, gen, self.settings.n_epochs)
        return {"loss": float(stats.sums[0]) / stats.steps,
                "grad_norm": stats.grad_norms / stats.steps}


# --------------------------------------------------------------------------- equivalence


def grads_of_one_step(fast: FastPPO, data, cfg: Zoo):
    """loss and gradients (separate-network order, before clipping) on minibatch 0..B."""
    obs, actions, advantages, returns = data
    b = cfg.batch_size
    olp = fast.old_log_prob(obs, actions)
    loss = fast.loss_fn(obs[:b], actions[:b], olp[:b], advantages[:b], returns[:b])[0]
    fast.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if fast.opts.fused_net:
        return float(loss), [g.detach().clone() for g in fast.net.separate(lambda p: p.grad)]
    return float(loss), [p.grad.detach().clone() for p in fast.params]


def check_equivalence(opts_list: dict[str, Options], cfg: Zoo = HALFCHEETAH) -> list[str]:
    """Each variant against the plain path: loss and gradients on one minibatch, and the
    parameters after one whole update from the same permutation seed."""
    lines = []
    policy, value = make_models(0, cfg)
    data = fake_rollout(policy, 1)
    # reference: plain path's first-minibatch loss and gradients
    p_ref, v_ref = clone_models(policy, value)
    params_ref = [*p_ref.parameters(), *v_ref.parameters()]
    obs, actions, advantages, returns = data
    b = cfg.batch_size
    with torch.no_grad():
        olp, _ = p_ref.log_prob_entropy(obs, actions)
    log_prob, entropy = p_ref.log_prob_entropy(obs[:b], actions[:b])
    log_ratio = log_prob - olp[:b]
    ratio = log_ratio.exp()
    mb_adv = normalize(advantages[:b])
    pg = -torch.min(ratio * mb_adv, torch.clamp(ratio, 1 - cfg.clip_range,
                                                1 + cfg.clip_range) * mb_adv).mean()
    vl = (v_ref(obs[:b]) - returns[:b]).pow(2).mean()
    ref_loss_t = pg + cfg.vf_coef * vl - cfg.ent_coef * entropy.mean()
    ref_loss_t.backward()
    ref_loss = float(ref_loss_t.detach())
    ref_grads = [p.grad.clone() for p in params_ref]
    # reference: parameters after one plain update
    p_up, v_up = clone_models(policy, value)
    params_up = [*p_up.parameters(), *v_up.parameters()]
    plain_update(p_up, v_up, adam(params_up, cfg.lr), params_up, data, cfg,
                 torch.Generator().manual_seed(7))
    ref_after = [p.detach().clone() for p in params_up]
    for name, opts in opts_list.items():
        if opts == "manual":
            p, v = clone_models(policy, value)
            man = ManualPPO(p, v, cfg)
            olp = man.log_prob(obs, actions)
            loss = float(man.loss_and_grad(obs[:b], actions[:b], olp[:b], advantages[:b],
                                           returns[:b])[0])
            grads = [t.clone() for t in man.separate("g")]
            p, v = clone_models(policy, value)
            man = ManualPPO(p, v, cfg)
            man.update(data, torch.Generator().manual_seed(7))
            after = man.separate("p")
            lines.append(_verdict(name, loss, ref_loss, grads, ref_grads, after, ref_after))
            continue
        p, v = clone_models(policy, value)
        fast = FastPPO(p, v, cfg, opts)
        loss, grads = grads_of_one_step(fast, data, cfg)
        p, v = clone_models(policy, value)
        fast = FastPPO(p, v, cfg, opts)
        fast.update(data, torch.Generator().manual_seed(7))
        if opts.fused_net:
            after = fast.net.separate(lambda q: q.detach())
        else:
            after = [q.detach() for q in fast.params]
        lines.append(_verdict(name, loss, ref_loss, grads, ref_grads, after, ref_after))
    return lines


def _verdict(name, loss, ref_loss, grads, ref_grads, after, ref_after) -> str:
    """One line; SystemExit on a mismatch. Tolerances: float32 rounding of the same sums in
    another order (grads 1e-4 relative to each tensor's largest entry; params 1e-4 absolute
    after 160 Adam steps of lr 2e-5, which move a parameter by up to 3e-3). The parameter
    bound was 1e-5 on the AVX-512 machine this was written on; on an AMD EPYC without it
    (2026-12-17) every stacked-network variant, the autograd one included, ends 4e-5 from
    the plain path in the value network after 20 epochs (3e-8 after 5): rounding in the
    other matmul kernel, amplified over the steps by the ReLU units that flip near 0."""
    gerr = max(float((g - r).abs().max() / (r.abs().max() + 1e-12))
               for g, r in zip(grads, ref_grads, strict=True))
    perr = max(float((a - r).abs().max()) for a, r in zip(after, ref_after, strict=True))
    ok = abs(loss - ref_loss) <= 1e-5 * max(1.0, abs(ref_loss)) and gerr < 1e-4 and perr < 1e-4
    line = (f"{name:28s} loss {loss:+.7f} (plain {ref_loss:+.7f})  max rel grad err "
            f"{gerr:.1e}  max |param diff| after an update {perr:.1e}  "
            f"{'OK' if ok else 'MISMATCH'}")
    if not ok:
        raise SystemExit("equivalence check failed: " + line)
    return line


# --------------------------------------------------------------------------- timing


def timed(fn: Callable[[], object]) -> float:
    t = CLOCK()
    fn()
    return CLOCK() - t


def median(xs) -> float:
    return float(statistics.median(xs))


def make_system(opts: Options | None, cfg: Zoo, seed: int = 0):
    """A closure running one update; None is the plain path."""
    policy, value = make_models(seed, cfg)
    data = fake_rollout(policy, seed + 1)
    gen = torch.Generator().manual_seed(seed + 2)
    if opts is None:
        params = [*policy.parameters(), *value.parameters()]
        optimizer = adam(params, cfg.lr)
        return lambda: plain_update(policy, value, optimizer, params, data, cfg, gen)
    if opts == "manual":
        man = ManualPPO(policy, value, cfg)
        return lambda: man.update(data, gen)
    fast = FastPPO(policy, value, cfg, opts)
    return lambda: fast.update(data, gen)


@dataclass(frozen=True)
class Run:
    """A system to time: one update per call, under its own flush-denormal and threads."""

    fn: Callable[[], object]
    flush: bool = False
    threads: int = 1
    steps: int = HALFCHEETAH.steps_per_update


def compare(systems: dict[str, Run], repeats: int, updates: int = 1,
            seed: int = 0) -> dict[str, float]:
    """ms per gradient step, median over repeats. Every repeat times every system once, in a
    fresh random order, so load that comes and goes on the shared machine (it moved single
    figures 2x within minutes) falls on all systems alike."""
    def one(run: Run) -> float:
        global CLOCK
        torch.set_flush_denormal(run.flush)
        torch.set_num_threads(run.threads)
        clock, CLOCK = CLOCK, (time.perf_counter if run.threads > 1 else CLOCK)
        dt = sum(timed(run.fn) for _ in range(updates))
        CLOCK = clock
        torch.set_flush_denormal(False)
        torch.set_num_threads(1)
        return 1e3 * dt / (updates * run.steps)

    for run in systems.values():  # warm-up (allocator, Adam state, MKL)
        one(run)
    rng = np.random.default_rng(seed)
    times: dict[str, list[float]] = {k: [] for k in systems}
    names = list(systems)
    for _ in range(repeats):
        for i in rng.permutation(len(names)):
            times[names[i]].append(one(systems[names[i]]))
    return {k: median(v) for k, v in times.items()}


def print_rows(title: str, rows: list[tuple[str, ...]], header: tuple[str, ...]) -> None:
    print(f"\n{title}")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    fmt = "| " + " | ".join(f"{{:{'<' if i == 0 else '>'}{w}}}" for i, w in
                            enumerate(widths)) + " |"
    print(fmt.format(*header))
    print("|" + "|".join(("-" * (w + 1) + ":") if i else "-" * (w + 2)
                         for i, w in enumerate(widths)) + "|")
    for r in rows:
        print(fmt.format(*r))


def breakdown(cfg: Zoo, repeats: int) -> dict[bool, dict[str, float]]:
    """Phases of the plain path, flush-denormal off and on alternating per repeat."""
    setups = {}
    for flush in (False, True):
        policy, value = make_models(0, cfg)
        data = fake_rollout(policy, 1)
        params = [*policy.parameters(), *value.parameters()]
        optimizer = adam(params, cfg.lr)
        gen = torch.Generator().manual_seed(2)
        setups[flush] = (policy, value, optimizer, params, data, cfg, gen)
        plain_update(*setups[flush])
    per = {f: {k: [] for k in Phases.NAMES} for f in setups}
    for _ in range(repeats):
        for flush, args in setups.items():
            torch.set_flush_denormal(flush)
            ph = Phases()
            plain_update(*args, ph)
            for k in Phases.NAMES:
                per[flush][k].append(1e3 * ph.s[k] / ph.steps)
    torch.set_flush_denormal(False)
    return {f: {k: median(v) for k, v in d.items()} for f, d in per.items()}


# --------------------------------------------------------------------------- SB3


def sb3_train(cfg: Zoo) -> Callable[[], None] | None:
    """SB3's PPO.train() on a filled rollout buffer of the same shapes (one update per call:
    the buffer is flattened once and reused), or None without stable-baselines3."""
    try:
        import gymnasium as gym
        from stable_baselines3 import PPO
        from stable_baselines3.common.logger import configure
        from stable_baselines3.common.vec_env import DummyVecEnv
    except ImportError:
        return None
    env = DummyVecEnv([lambda: gym.make(cfg.env_id)])
    model = PPO("MlpPolicy", env, n_steps=N_STEPS, batch_size=cfg.batch_size,
                n_epochs=cfg.n_epochs, learning_rate=cfg.lr, clip_range=cfg.clip_range,
                ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm,
                policy_kwargs=dict(log_std_init=cfg.log_std_init, ortho_init=False,
                                   activation_fn=nn.ReLU,
                                   net_arch=dict(pi=list(cfg.hidden), vf=list(cfg.hidden))),
                device="cpu", seed=0, verbose=0)
    model.set_logger(configure(None, []))
    model._current_progress_remaining = 1.0
    buf = model.rollout_buffer
    rng = np.random.default_rng(0)
    obs_dim = env.observation_space.shape[0]
    with torch.no_grad():
        for t in range(N_STEPS):
            o = rng.standard_normal((1, obs_dim)).astype(np.float32)
            actions, values, log_probs = model.policy(torch.as_tensor(o))
            buf.add(o, actions.numpy(), rng.standard_normal(1).astype(np.float32),
                    np.array([t == 0]), values, log_probs)
        buf.compute_returns_and_advantage(torch.zeros(1, 1), np.zeros(1, dtype=bool))
    return model.train


# --------------------------------------------------------------------------- denormals


def mujoco_bench():
    """benchmarks/mujoco.py as a module (by path: under its own name it would shadow the
    ``mujoco`` package)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("mujoco_bench",
                                                  Path(__file__).parent / "mujoco.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def count_tiny(tensors) -> tuple[int, int]:
    """(denormal count, total): 0 < |x| < FLT_MIN."""
    tiny = total = 0
    for t in tensors:
        a = t.detach().abs()
        tiny += int(((a > 0) & (a < FLT_MIN)).sum())
        total += a.numel()
    return tiny, total


class PlainPPO:
    """plain_update behind FastPPO's interface (update, values, actor)."""

    def __init__(self, policy: GaussianPolicy, value: ValueNetwork, cfg: Zoo):
        self.policy, self.value, self.cfg = policy, value, cfg
        self.params = [*policy.parameters(), *value.parameters()]
        self.optimizer = adam(self.params, cfg.lr)

    def update(self, data, gen):
        return plain_update(self.policy, self.value, self.optimizer, self.params, data,
                            self.cfg, gen)

    @torch.no_grad()
    def values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value(obs)

    def actor(self, rng, action_space):
        from rlfoundations.nn import NumpyActor

        return NumpyActor(self.policy, rng, action_space)


def fast_values(fast: FastPPO, obs: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return fast.heads(obs)[2]


def fast_actor(fast: FastPPO, rng, action_space):
    """A NumpyActor reading the fast path's own parameters (views, never stale)."""
    from rlfoundations.nn import NumpyActor

    actor = NumpyActor(fast.policy if not fast.opts.fused_net else make_models(0, fast.cfg)[0],
                       rng, action_space)
    if fast.opts.fused_net:
        actor.layers = [(w.detach().numpy(), b.detach().numpy())
                        for w, b in fast.net.policy_layers()]
        actor.log_std = fast.net.log_std.detach().numpy()
    return actor


def mini_train(cfg: Zoo, updates: int, opts: Options | None, seed: int = 0,
               census: bool = False) -> dict:
    """Zoo-settings PPO on the real env for ``updates`` rollouts of 512 steps: observations
    normalized and rewards scaled with rlfoundations.normalization (VecNormalize's maths),
    GAE from rlfoundations.advantages, the update by the plain path (opts None) or FastPPO.
    Returns collection and update seconds (and a denormal count per update if ``census``)."""
    import gymnasium as gym

    from rlfoundations.advantages import gae
    from rlfoundations.normalization import ObservationNormalizer, RewardScaler

    env = gym.make(cfg.env_id)
    policy, value = make_models(seed, cfg)
    if opts is None:
        learner = PlainPPO(policy, value, cfg)
        values, actor = learner.values, learner.actor(np.random.default_rng(seed),
                                                      env.action_space)
    elif opts == "manual":
        from rlfoundations.nn import NumpyActor

        learner = ManualPPO(policy, value, cfg)
        values = learner.values
        actor = NumpyActor(policy, np.random.default_rng(seed), env.action_space)
        actor.layers = [(w.numpy(), b.numpy()) for w, b in learner.policy_layers()]
        actor.log_std = learner.p["log_std"].numpy()
    else:
        learner = FastPPO(policy, value, cfg, opts)
        values = lambda o: fast_values(learner, o)  # noqa: E731
        actor = fast_actor(learner, np.random.default_rng(seed), env.action_space)
    onorm, rscale = ObservationNormalizer(cfg.obs_dim), RewardScaler(1, cfg.gamma)
    gen = torch.Generator().manual_seed(seed)
    raw, _ = env.reset(seed=seed)
    collect_s = update_s = 0.0
    lines = []
    obs = np.zeros((N_STEPS + 1, cfg.obs_dim), np.float32)
    act = np.zeros((N_STEPS, cfg.act_dim), np.float32)
    rew = np.zeros(N_STEPS)
    term = np.zeros(N_STEPS, bool)
    trunc = np.zeros(N_STEPS, bool)
    for u in range(updates):
        t0 = CLOCK()
        o = onorm(raw[None])
        for t in range(N_STEPS):
            obs[t] = o[0]
            a, env_a = actor.act(o)
            act[t] = a[0]
            raw, r, term[t], trunc[t], _ = env.step(env_a[0])
            done = term[t] or trunc[t]
            rew[t] = rscale(np.array([r]), np.array([done]))[0]
            if done:  # SB3-style same-step reset: the next obs is the reset one
                raw, _ = env.reset()
            o = onorm(raw[None])
        obs[N_STEPS] = o[0]
        t1 = CLOCK()
        v = values(torch.from_numpy(obs)).double().numpy()
        # an episode end cuts the bootstrap: terminated -> 0, truncated -> treat as cut too
        # (SB3 bootstraps truncation with V(final obs); fine for a timing and census run)
        adv, ret = gae(rew[:, None], v[:-1, None], v[1:, None], (term | trunc)[:, None],
                       np.zeros((N_STEPS, 1), bool), cfg.gamma, cfg.gae_lambda)
        data = (torch.from_numpy(obs[:-1].copy()), torch.from_numpy(act.copy()),
                torch.from_numpy(adv[:, 0].astype(np.float32)),
                torch.from_numpy(ret[:, 0].astype(np.float32)))
        learner.update(data, gen)
        t2 = CLOCK()
        collect_s += t1 - t0
        update_s += t2 - t1
        if census:
            params = learner.params
            states = [x for st in learner.optimizer.state.values() for k, x in st.items()
                      if k != "step"]
            pt, pn = count_tiny(params)
            gt, gn = count_tiny([p.grad for p in params if p.grad is not None])
            st, sn = count_tiny(states)
            lines.append(f"after update {u + 1:2d} ({(u + 1) * N_STEPS} env steps): denormals "
                         f"in params {pt}/{pn}, grads {gt}/{gn}, Adam moments {st}/{sn}")
    env.close()
    return {"collect_s": collect_s, "update_s": update_s, "env_steps": updates * N_STEPS,
            "census": lines}


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--updates", type=int, default=2, help="updates per timed repeat")
    ap.add_argument("--no-sb3", action="store_true")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--denormals", type=int, default=10,
                    help="updates of real HalfCheetah training for the denormal census (0: skip)")
    ap.add_argument("--train-updates", type=int, default=4,
                    help="updates per end-to-end training measurement (0: skip)")
    ap.add_argument("--train-repeats", type=int, default=3)
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="cpu: this thread's CPU time (robust to load); wall: perf_counter")
    args = ap.parse_args(argv)
    global CLOCK
    CLOCK = time.thread_time if args.clock == "cpu" else time.perf_counter
    torch.set_num_threads(1)
    cfg = HALFCHEETAH
    steps = cfg.steps_per_update
    print(f"clock: {args.clock}; torch {torch.__version__}, {torch.get_num_threads()} thread(s); "
          f"HalfCheetah Zoo "
          f"shapes: {N_STEPS} transitions, minibatch {cfg.batch_size}, {cfg.n_epochs} epochs = "
          f"{steps} gradient steps per update; repeats {args.repeats} x {args.updates} updates")

    print("\n## Equivalence with the plain path")
    variants = {
        "fused Adam (plain)": PLAIN_OPTS,
        "foreach Adam": replace(PLAIN_OPTS, adam="foreach"),
        "manual clip": replace(PLAIN_OPTS, manual_clip=True),
        "slice minibatches": replace(PLAIN_OPTS, slice_minibatches=True),
        "inference_mode": replace(PLAIN_OPTS, inference_mode=True),
        "fused net (addmm + bmm)": replace(PLAIN_OPTS, fused_net=True),
        "lazy metrics": replace(PLAIN_OPTS, lazy_metrics=True),
        "all combined": ALL_FAST,
        "hand-written backward": "manual",
    }
    for line in check_equivalence(variants, cfg):
        print(line)

    # 1. the breakdown
    bd = breakdown(cfg, args.repeats)
    rows = [(k, f"{bd[False][k]:.3f}", f"{bd[True][k]:.3f}") for k in Phases.NAMES]
    rows.append(("total", f"{sum(bd[False].values()):.3f}", f"{sum(bd[True].values()):.3f}"))
    print_rows("## 1. Plain path, ms per gradient step by phase (median of repeats)", rows,
               ("phase", "flush_denormal off", "flush_denormal on"))

    # 2. each speed-up alone, then combined
    def run(opts, flush=False, threads=1, zoo=cfg):
        return Run(make_system(opts, zoo), flush, threads, zoo.steps_per_update)

    singles = {
        "plain (fused Adam, clip_grad_norm_, fancy indexing)": run(None),
        "plain + flush_denormal": run(None, True),
        "Adam foreach instead of fused": run(replace(PLAIN_OPTS, adam="foreach")),
        "Adam for-loop": run(replace(PLAIN_OPTS, adam="loop")),
        "manual global-norm clip": run(replace(PLAIN_OPTS, manual_clip=True)),
        "permute once per epoch + slices": run(replace(PLAIN_OPTS, slice_minibatches=True)),
        "inference_mode for old log-probs": run(replace(PLAIN_OPTS, inference_mode=True)),
        "metrics without per-step .item()": run(replace(PLAIN_OPTS, lazy_metrics=True)),
        "fused policy+value net": run(replace(PLAIN_OPTS, fused_net=True)),
        "all combined": run(ALL_FAST),
        "all combined + flush_denormal": run(ALL_FAST, True),
        "hand-written backward, flat params (ManualPPO)": run("manual"),
        "ManualPPO + flush_denormal": run("manual", True),
    }
    res = compare(singles, args.repeats, args.updates)
    base = res["plain (fused Adam, clip_grad_norm_, fancy indexing)"]
    rows = [(k, f"{v:.3f}", f"{base / v:.2f}x") for k, v in res.items()]
    print_rows("## 2. Speed-ups one by one and combined, ms per gradient step (1 thread)", rows,
               ("system", "ms", "vs plain"))

    # 3. threads
    res = compare({f"{name}, {t} thread(s)": run(o, True, t)
                   for name, o in (("plain", None), ("ManualPPO", "manual")) for t in (1, 2)},
                  args.repeats, args.updates)
    print_rows("## 3. torch threads (flush_denormal on), ms per gradient step",
               [(k, f"{v:.3f}") for k, v in res.items()], ("system", "ms"))

    if not args.no_compile:
        try:
            policy, value = make_models(0, cfg)
            data = fake_rollout(policy, 1)
            gen = torch.Generator().manual_seed(2)
            fast = FastPPO(policy, value, cfg, replace(ALL_FAST, compile=True))
            torch.set_flush_denormal(True)
            t_compile = timed(lambda: fast.update(data, gen))
            res = compare({"all combined + flush": run(ALL_FAST, True),
                           "all combined + flush + torch.compile(loss)":
                               Run(lambda: fast.update(data, gen), True)},
                          args.repeats, args.updates)
            rows = [(k, f"{v:.3f}") for k, v in res.items()]
            rows.append(("first update with compile (s)", f"{t_compile:.1f}"))
        except Exception as exc:  # noqa: BLE001 - report, do not die: compile is optional
            rows = [("torch.compile failed", f"{type(exc).__name__}: {str(exc)[:80]}")]
        print_rows("## 3b. torch.compile, ms per gradient step", rows, ("system", "ms"))

    if not args.no_sb3:
        rows = []
        for zoo in (HALFCHEETAH, HOPPER):
            train = sb3_train(zoo)
            if train is None:
                rows = [("stable-baselines3 not installed", "-", "-")]
                break
            res = compare({"SB3 PPO.train()": Run(train, False, 1, zoo.steps_per_update),
                           "SB3 PPO.train() + flush": Run(train, True, 1, zoo.steps_per_update),
                           "ours plain": run(None, False, zoo=zoo),
                           "ours plain + flush": run(None, True, zoo=zoo),
                           "ours all combined + flush": run(ALL_FAST, True, zoo=zoo),
                           "ours ManualPPO + flush": run("manual", True, zoo=zoo)},
                          args.repeats, args.updates)
            sb3 = res["SB3 PPO.train()"]
            rows += [(f"{zoo.env_id} shapes ({zoo.steps_per_update} steps of {zoo.batch_size})",
                      k, f"{v:.3f}", f"{sb3 / v:.2f}x") for k, v in res.items()]
        print_rows("## 4. Stable-Baselines3 on the same shapes, ms per gradient step (1 thread)",
                   rows, ("shapes", "system", "ms", "SB3 / system"))

    if args.denormals:
        print(f"\n## 5. Denormals in real training ({cfg.env_id}, plain path, flush off)")
        torch.set_flush_denormal(False)
        for line in mini_train(cfg, args.denormals, None, census=True)["census"]:
            print(line)

    if args.train_updates:
        rows = []
        for zoo in (HALFCHEETAH, HOPPER):
            res = {}
            for _ in range(args.train_repeats):
                for name, opts, flush in (("plain", None, False), ("plain + flush", None, True),
                                          ("all combined + flush", ALL_FAST, True),
                                          ("ManualPPO + flush", "manual", True)):
                    torch.set_flush_denormal(flush)
                    res.setdefault(name, []).append(mini_train(zoo, args.train_updates, opts))
                torch.set_flush_denormal(False)
                if not args.no_sb3:
                    r = mujoco_bench().sb3_fixed(zoo.env_id, 0, args.train_updates * N_STEPS,
                                                 eval_episodes=0)
                    total = r["train_cpu_s"] if args.clock == "cpu" else r["train_s"]
                    res.setdefault("SB3 learn() + VecNormalize", []).append(
                        {"collect_s": float("nan"), "update_s": float("nan"),
                         "total_s": total, "env_steps": r["env_steps"]})
            for name, rs in res.items():
                c = median(r["collect_s"] for r in rs)
                u = median(r["update_s"] for r in rs)
                total = median(r.get("total_s", r["collect_s"] + r["update_s"]) for r in rs)
                n = rs[0]["env_steps"]
                rows.append((zoo.env_id, name, f"{1e6 * c / n:.0f}",
                             f"{1e3 * u / (n / N_STEPS * zoo.steps_per_update):.3f}",
                             f"{n / total:.0f}"))
        print_rows(f"## 6. Zoo-settings training on the real env, {args.train_updates} updates "
                   f"x 512 steps, median of {args.train_repeats}", rows,
                   ("env", "update path", "collect us/step", "update ms/grad step",
                    "env steps/s"))


if __name__ == "__main__":
    main(sys.argv[1:])
