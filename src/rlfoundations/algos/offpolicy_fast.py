"""DQN's, SAC's and TD3's gradient step with the backward pass by hand (no autograd graph).

The same step as the autograd one in ``dqn.py``, ``sac.py`` and ``td3.py`` (the reference;
``tests/test_offpolicy.py`` compares the two on losses, parameters, targets and Adam's
moments, on every network shape the shipped presets build), arranged for the CPU as
``ppo_fast`` arranges PPO's:

- every module's parameters are views of one flat float32 buffer (``flatten``, done when the
  algorithm builds its networks, on either path), with a flat gradient buffer beside it, so
  Adam is one fused kernel per optimizer (``ppo_fast.adam_step``), clipping one norm, and a
  target's Polyak step one ``lerp_``: theta' <- theta' + tau (theta - theta');
- the K critics are stacked (``TwinQ``'s (K, in, out) weights), each layer one batched
  product into one (K, B, out) tensor (``stacked_mm``):

      x = [s, a],   h_0 = x,   h_l = act(h_{l-1} W_l + b_l),   Q_k = h_L W_{L+1} + b_{L+1}

  and each layer's backward is written out: dW_l = h_{l-1}^T dh_l, db_l = sum_i dh_l,
  dh_{l-1} = (dh_l W_l^T) act'(h_{l-1}); the actors are plain MLPs with the same backward;
- the actor's loss reaches the critics' input only: its backward through them stops at
  dQ/da (no critic parameter gradients are formed).

SAC (B the minibatch, eps ~ N(0, 1) fixed noise, a = tanh(u), u = mu + sigma eps):

    log pi(a|s) = sum_j [ -eps_j^2/2 - log sigma_j - log(2 pi)/2
                          - 2 (log 2 - u_j - softplus(-2 u_j)) ]
    L_alpha = -mean_i log alpha (log pi_i + H*)       dL_alpha/dlog alpha = -mean_i (log pi_i + H*)
    y_i     = R_i + discount_i (1 - term_i) (min_k Q'_k(s'_i, a'_i) - alpha log pi(a'_i|s'_i))
    L_Q     = 1/2 sum_k mean_i (Q_k(s_i, a_i) - y_i)^2     dL_Q/dQ_ki = (Q_ki - y_i) / B
    L_pi    = mean_i [ alpha log pi(a_i|s_i) - min_k Q_k(s_i, a_i) ]
      dL_pi/da_i        = -(1/B) dQ_k*/da,   k* = argmin_k Q_k(s_i, a_i)
      dL_pi/du_ij       = dL_pi/da_ij (1 - a_ij^2) + (alpha/B) 2 a_ij   (d log pi/du = 2 tanh u)
      dL_pi/dmu_ij      = dL_pi/du_ij
      dL_pi/dlog sig_ij = (dL_pi/du_ij sigma_ij eps_ij - alpha/B) [MIN <= raw_ij <= MAX]

(raw the head's log sigma before its clip to [MIN, MAX] = [LOG_STD_MIN, LOG_STD_MAX]).

The actor runs once on [s; s'] (2B rows): its s' half gives a' and log pi(a'|s') for the
target, its s half the actions of L_alpha and L_pi (the actor does not move before its own
step, so this is the reference's two forwards). The noise is drawn in the reference's order
(eps for s, then for s').

TD3 (mu = tanh(f_theta(s)), the smoothing noise drawn as the reference draws it):

    a'_i = clip(mu'(s'_i) + clip(eps_i, -c, c), -1, 1)
    y_i  = R_i + discount_i (1 - term_i) min_k Q'_k(s'_i, a'_i)
    L_Q  = sum_k mean_i (Q_k(s_i, a_i) - y_i)^2        dL_Q/dQ_ki = 2 (Q_ki - y_i) / B
    L_mu = -mean_i Q_1(s_i, mu(s_i))                 dL_mu/df_i = -(1/B) dQ_1/da (1 - mu_i^2)

DQN (Q_phi(s, .) one MLP with an output per action, Q' its target; Double DQN: the
argmax from Q_phi, which then runs once on [s; s'] as SAC's actor does):

    y_i      = R_i + discount_i (1 - term_i) max_a' Q'(s'_i, a')   (Double: Q'(s'_i, argmax Q))
    d_i      = Q_phi(s_i, a_i) - y_i
    L_huber  = mean_i [ d_i^2/2 if |d_i| < 1 else |d_i| - 1/2 ]    dL/dQ_i(a_i) = clip(d_i, -1, 1)/B
    L_mse    = mean_i d_i^2                                          dL/dQ_i(a_i) = 2 d_i / B

and zero for the other actions' outputs; the gradient's norm before clipping is a metric.

The modules stay the owners of the parameters (their tensors are the views), so
checkpoints, evaluation, the numpy actors and resume read them unchanged. Adam's moments
live here while this path runs; they are handed to ``torch.optim.Adam``'s state before a
checkpoint and when the reference takes over (``store_adam``), and read back from it after
a checkpoint is loaded (``load_adam``), so a checkpoint does not depend on which path wrote
it. The metrics of each step are summed into one tensor (``MetricSums``), read once a
trainer batch: no per-step ``float()``.

``unsupported`` says which networks this path computes; SAC and TD3 take the reference for
any other, with ``fast_update=False``, and while ``rlfoundations.reference.forced()``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from rlfoundations.algos.ppo_fast import activation_backward, adam_step
from rlfoundations.nn import ACTIVATIONS, LOG_2PI, CategoricalPolicy
from rlfoundations.qnets import DeterministicPolicy, SquashedGaussianPolicy, TwinQ
from rlfoundations.settings import LOG_STD_MAX, LOG_STD_MIN


def flatten(module: nn.Module) -> torch.Tensor:
    """Make every parameter of ``module`` a view of one new flat float32 buffer (returned),
    values kept. The parameters stay the same objects (an optimizer built on them, or
    before, keeps working); ``load_state_dict`` copies into the views."""
    params = list(module.parameters())
    flat = torch.empty(sum(p.numel() for p in params), dtype=torch.float32)
    i = 0
    with torch.no_grad():
        for p in params:
            n = p.numel()
            flat[i:i + n].copy_(p.reshape(-1))
            p.data = flat[i:i + n].view_as(p)
            i += n
    return flat


def views_flat(params: Sequence[torch.Tensor], flat: torch.Tensor) -> bool:
    """Whether ``params`` are, in order, contiguous views that tile ``flat``."""
    i = 0
    for p in params:
        if (p.dtype != torch.float32 or p.device.type != "cpu" or not p.is_contiguous()
                or p.untyped_storage().data_ptr() != flat.untyped_storage().data_ptr()
                or p.storage_offset() != flat.storage_offset() + i):
            return False
        i += p.numel()
    return i == flat.numel()


class FlatParams:
    """A module's parameters as one flat buffer, its gradient buffer and Adam's moments."""

    def __init__(self, module: nn.Module, flat: torch.Tensor):
        self.params = list(module.parameters())
        if not views_flat(self.params, flat):
            raise ValueError("the module's parameters are not views of its flat buffer")
        self.flat = flat
        self.grad = torch.zeros_like(flat)
        self.exp_avg, self.exp_avg_sq = torch.zeros_like(flat), torch.zeros_like(flat)
        self.step_count = torch.zeros(())  # float32, as torch.optim.Adam keeps it on the CPU
        self.adam_loaded = False

    def of(self, p: torch.Tensor, buf: torch.Tensor | None = None) -> torch.Tensor:
        """The part of ``buf`` (default: the gradient) that sits where ``p`` sits in flat."""
        buf = self.grad if buf is None else buf
        i = p.storage_offset() - self.flat.storage_offset()
        return buf[i:i + p.numel()].view(p.shape)

    def load_adam(self, opt: torch.optim.Optimizer) -> None:
        """Adam's moments and step count from ``opt``'s state (zeros where it has none)."""
        self.exp_avg.zero_()
        self.exp_avg_sq.zero_()
        self.step_count.zero_()
        for p in self.params:
            state = opt.state.get(p)
            if state:
                self.of(p, self.exp_avg).copy_(state["exp_avg"])
                self.of(p, self.exp_avg_sq).copy_(state["exp_avg_sq"])
                self.step_count.fill_(float(state["step"]))
        self.adam_loaded = True

    def store_adam(self, opt: torch.optim.Optimizer) -> None:
        """Adam's moments and step count into ``opt``'s state, as its own step leaves them."""
        if not self.adam_loaded or float(self.step_count) == 0:
            return
        for p in self.params:
            opt.state[p] = {"step": self.step_count.clone(),
                            "exp_avg": self.of(p, self.exp_avg).clone(),
                            "exp_avg_sq": self.of(p, self.exp_avg_sq).clone()}

    def adam(self, opt: torch.optim.Optimizer, max_norm: float | None,
             want_norm: bool = False) -> torch.Tensor | None:
        """One step of ``opt`` (its lr, betas, eps) on the gradient buffer, after clipping its
        norm to ``max_norm`` as ``torch.nn.utils.clip_grad_norm_`` does; the norm before
        clipping (None where neither ``max_norm`` nor ``want_norm`` asked for it)."""
        if not self.adam_loaded:
            self.load_adam(opt)
        norm = None
        if max_norm is not None or want_norm:
            norm = torch.linalg.vector_norm(self.grad)
        if max_norm is not None:
            assert norm is not None
            self.grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        group = opt.param_groups[0]
        adam_step(self.flat, self.grad, self.exp_avg, self.exp_avg_sq, self.step_count,
                  group["lr"], betas=group["betas"], eps=group["eps"])
        return norm


def polyak_flat(target: torch.Tensor, source: torch.Tensor, tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta' on flat buffers (tau = 1: a copy)."""
    if tau == 1.0:
        target.copy_(source)
    else:
        target.lerp_(source, tau)


WIDE = 64
"""Widths from which a weight gradient's product is formed in either orientation with the
same bytes at one and two threads (the threads split its rows or columns, not its sum)."""


def weight_grad(out: torch.Tensor, h: torch.Tensor, dh: torch.Tensor) -> None:
    """dW = h^T dh into ``out``, a (in, out) view (or (K, in, out) stacked), the product
    formed with the wider of (in, out) as its rows: where they are few (an action head's 6,
    an observation's 11) this build splits the sum over the minibatch between two threads,
    and the thread count would change the numbers (a test checks it does not); where both
    are wide (``WIDE``: TD3's 400 by 300) it is written straight into whichever orientation
    is contiguous (a transposing copy of the gradient costs more than the choice saves)."""
    if out.dim() == 3:  # stacked: one batched product (its threads split the critics, not
        # the sum), or one per critic where a width is 1 (``stacked_mm``)
        if min(out.shape[1:]) > 1 and out.is_contiguous():
            torch.bmm(h.mT, dh, out=out)
        else:
            for j in range(out.shape[0]):
                weight_grad(out[j], h[j], dh[j])
        return
    rows, cols = out.shape[-2], out.shape[-1]
    either = rows == cols or min(rows, cols) >= WIDE  # then: the contiguous orientation
    if out.is_contiguous() if either else rows > cols:
        a, b, target = h.mT, dh, out
    else:
        a, b, target = dh.mT, h, out.mT
    if target.is_contiguous():
        torch.matmul(a, b, out=target)
    else:
        target.copy_(torch.matmul(a, b))


class Mlp:
    """Linear layers (out, in) with the activation between them, on views of a flat buffer."""

    def __init__(self, linears: list[nn.Linear], tanh: bool, flat: FlatParams | None):
        self.layers = [(m.weight.detach(), m.bias.detach()) for m in linears]
        self.grads = ([] if flat is None
                      else [(flat.of(m.weight), flat.of(m.bias)) for m in linears])
        self.tanh = tanh

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """[x, h_1, ..., out]."""
        hs = [x]
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            h = torch.addmm(b, hs[-1], w.t())
            if i < last:
                h = h.tanh_() if self.tanh else h.relu_()
            hs.append(h)
        return hs

    def backward(self, hs: list[torch.Tensor], dout: torch.Tensor, rows: int) -> None:
        """The parameter gradients of the first ``rows`` rows, from dL/dout (rows, n_out)."""
        dh = dout
        for i in range(len(self.layers) - 1, -1, -1):
            gw, gb = self.grads[i]
            h_in = hs[i][:rows]
            weight_grad(gw.t(), h_in, dh)
            torch.sum(dh, 0, out=gb)
            if i > 0:
                dh = activation_backward(torch.mm(dh, self.layers[i][0]), h_in, self.tanh)


def stacked_mm(a: torch.Tensor, b: torch.Tensor,
               bias: torch.Tensor | None = None) -> torch.Tensor:
    """a (K, B, n) @ b (K, n, m) (+ bias (K, 1, m)): (K, B, m), one batched product
    (``bmm``/``baddbmm``; at two threads each critic's product runs on a thread of its own,
    the same bytes as at one). Where a width is 1, a critic's output layer, this build's
    batched kernel is several times slower: n = 1 is an outer product, one broadcast
    multiply (the same numbers: no sum), and m = 1 is K ``mm``/``addmm``
    (``benchmarks/offpolicy_update.py`` times the step)."""
    if a.shape[2] == 1 and bias is None:
        return torch.mul(a, b)
    if b.shape[2] > 1:
        return torch.bmm(a, b) if bias is None else torch.baddbmm(bias, a, b)
    out = torch.empty(b.shape[0], a.shape[1], b.shape[2])
    for j in range(b.shape[0]):
        if bias is None:
            torch.mm(a[j], b[j], out=out[j])
        else:
            torch.addmm(bias[j], a[j], b[j], out=out[j])
    return out


class Stacked:
    """A ``TwinQ``'s K critics, each layer one batched product, on its flat buffer's views."""

    def __init__(self, q: TwinQ, flat: FlatParams | None):
        self.k, self.tanh = q.k, q.activation == "tanh"
        self.layers = [(w.detach(), b.detach()) for w, b in q.layers()]
        self.grads = ([] if flat is None
                      else [(flat.of(w), flat.of(b)) for w, b in q.layers()])

    def forward(self, x: torch.Tensor, first: int | None = None) -> list[torch.Tensor]:
        """[x expanded to (K, B, in), h_1, ..., Q (K, B, 1)] (only the ``first`` critics)."""
        k = self.k if first is None else first
        h = x.unsqueeze(0).expand(k, *x.shape)
        hs = [h]
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            if first is not None:
                w, b = w[:first], b[:first]
            h = stacked_mm(h, w, b)
            if i < last:
                h = h.tanh_() if self.tanh else h.relu_()
            hs.append(h)
        return hs

    def backward_params(self, hs: list[torch.Tensor], dq: torch.Tensor) -> None:
        """The parameter gradients from dL/dQ (K, B, 1)."""
        dh = dq
        for i in range(len(self.layers) - 1, -1, -1):
            gw, gb = self.grads[i]
            weight_grad(gw, hs[i], dh)
            torch.sum(dh, 1, keepdim=True, out=gb)
            if i > 0:
                dh = activation_backward(stacked_mm(dh, self.layers[i][0].transpose(1, 2)),
                                         hs[i], self.tanh)

    def backward_input(self, hs: list[torch.Tensor], dq: torch.Tensor,
                       start: int) -> torch.Tensor:
        """dL/dx[:, start:] (B, in - start), summed over the critics in ``hs``, from dL/dQ;
        no parameter gradient is formed."""
        k = hs[0].shape[0]
        dh = dq
        for i in range(len(self.layers) - 1, 0, -1):
            dh = activation_backward(stacked_mm(dh, self.layers[i][0][:k].transpose(1, 2)),
                                     hs[i], self.tanh)
        w0 = self.layers[0][0][:k, start:]
        dx = stacked_mm(dh, w0.transpose(1, 2))
        return dx[0] if k == 1 else dx.sum(0)


class MetricSums:
    """Per-step metrics summed in one tensor; read once (``take``) per trainer batch."""

    def __init__(self, names: Sequence[str]):
        self.names = list(names)
        self.sums = torch.zeros(len(self.names))
        self.row = torch.zeros(len(self.names))
        self.seen = [False] * len(self.names)

    def add(self, values: list[torch.Tensor], at: int = 0) -> None:
        """Add ``values`` (0-d tensors) to the sums of names[at:at + len(values)]."""
        row = self.row[at:at + len(values)]
        torch.stack(values, out=row)
        self.sums[at:at + len(values)] += row
        if not self.seen[at]:
            self.seen[at:at + len(values)] = [True] * len(values)

    def take(self) -> dict[str, float]:
        """The sums so far, by name (names never added left out), and zero them."""
        values = self.sums.tolist()
        out = {n: v for n, v, seen in zip(self.names, values, self.seen, strict=True) if seen}
        self.reset()
        return out

    def reset(self) -> None:
        self.sums.zero_()
        self.seen = [False] * len(self.names)


def _linears(modules: Sequence[nn.Module], act: type[nn.Module]) -> list[nn.Linear] | None:
    """The Linear layers of a chain Linear, act, Linear, ..., Linear (None: not that chain)."""
    out: list[nn.Linear] = []
    for i, m in enumerate(modules):
        want = nn.Linear if i % 2 == 0 else act
        if type(m) is not want:
            return None
        if isinstance(m, nn.Linear):
            if m.bias is None:
                return None
            out.append(m)
    return out if len(modules) % 2 == 1 else None


def actor_linears(policy: nn.Module) -> list[nn.Linear] | None:
    """The acting network's Linear layers in order (SAC's or TD3's actor, DQN's Q), where
    it is a chain this path computes."""
    act = ACTIVATIONS.get(getattr(policy, "activation", ""))
    if act is None:
        return None
    if type(policy) is SquashedGaussianPolicy:
        return _linears([*policy.trunk, policy.head], act)
    if type(policy) is DeterministicPolicy or type(policy) is CategoricalPolicy:
        return _linears(list(policy.net), act)
    return None


def unsupported(policy: nn.Module, q: nn.Module | None = None) -> str | None:
    """Why this path cannot compute these networks (None: it can): exactly a
    ``SquashedGaussianPolicy``, ``DeterministicPolicy`` or (DQN's Q, ``q`` None)
    ``CategoricalPolicy`` whose layers are Linear and the named activation (relu or tanh) in
    turn, with a ``TwinQ`` (SAC, TD3), float32 on the CPU."""
    if actor_linears(policy) is None:
        return f"the network {type(policy).__name__} is not an MLP this path computes"
    if q is not None and (type(q) is not TwinQ or q.activation not in ACTIVATIONS):
        return "the critics are not a TwinQ with relu or tanh"
    params = [*policy.parameters(), *(() if q is None else q.parameters())]
    if any(p.dtype != torch.float32 or p.device.type != "cpu" for p in params):
        return "the parameters are not float32 on the CPU"
    return None


class _Fast:
    """What the DQN, SAC and TD3 steps share: the flat parameters of each optimized module."""

    flats: dict[str, FlatParams]
    """By optimizer name."""

    def store_adam(self, optimizers: dict[str, torch.optim.Optimizer]) -> None:
        for name, flat in self.flats.items():
            flat.store_adam(optimizers[name])

    def forget_adam(self) -> None:
        """Read Adam's state from the optimizers again at the next step (after a load, or
        after the reference moved it)."""
        for flat in self.flats.values():
            flat.adam_loaded = False

    critic: Stacked
    max_norm: float | None

    def critic_step(self, x: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor,
                    y: torch.Tensor, c: float, opt: torch.optim.Optimizer
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The critics' step on L_Q = c sum_k mean_i (Q_k(s_i, a_i) - y_i)^2 (SAC: c = 1/2,
        TD3: c = 1), dL_Q/dQ_k = 2 c (Q_k - y) / B; (L_Q, mean Q). ``x`` the input
        workspace."""
        b = y.shape[0]
        hq = self.critic.forward(_cat(x, obs, actions))
        q = hq[-1]
        diff = q.squeeze(-1) - y
        q_loss = diff.square().sum().mul_(c / b)
        q_mean = q.mean()
        self.critic.backward_params(hq, diff.mul_(2.0 * c / b).unsqueeze(-1))
        self.flats["critic"].adam(opt, self.max_norm)
        return q_loss, q_mean


def _cat(out: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    n = left.shape[1]
    out[:, :n].copy_(left)
    out[:, n:].copy_(right)
    return out


class SACStep(_Fast):
    """SAC's gradient step by hand (the module docstring's equations) on ``agent``'s networks
    (a ``SAC``, whose modules are flattened: ``agent.flat``)."""

    def __init__(self, agent: Any):
        self.agent, s = agent, agent.s
        self.max_norm = s.max_grad_norm
        self.act_dim, self.obs_dim = agent.act_dim, agent.obs_dim
        self.flats = {"actor": FlatParams(agent.policy, agent.flat["policy"]),
                      "critic": FlatParams(agent.q, agent.flat["q"])}
        if agent.auto_alpha:
            self.flats["alpha"] = FlatParams(agent.log_alpha, agent.flat["log_alpha"])
        linears = actor_linears(agent.policy)
        assert linears is not None
        tanh = agent.policy.activation == "tanh"
        self.actor = Mlp(linears, tanh, self.flats["actor"])
        self.critic = Stacked(agent.q, self.flats["critic"])
        self.target = Stacked(agent.q_target, None)
        self.log_alpha = agent.log_alpha.value.detach()
        names = ["q_loss", "actor_loss", "alpha", "q_mean", "entropy"]
        self.metrics = MetricSums(names + (["alpha_loss"] if agent.auto_alpha else []))
        self.log_norm = 0.5 * LOG_2PI + 2.0 * math.log(2.0)
        self._ws: dict[int, dict[str, torch.Tensor]] = {}
        self.k_index = torch.arange(agent.q.k).view(-1, 1)

    def workspace(self, b: int) -> dict[str, torch.Tensor]:
        ws = self._ws.get(b)
        if ws is None:
            n_in, a = self.obs_dim + self.act_dim, self.act_dim
            ws = self._ws[b] = {"obs2": torch.empty(2 * b, self.obs_dim),
                                "eps": torch.empty(2 * b, a), "x": torch.empty(b, n_in),
                                "dout": torch.empty(b, 2 * a)}
        return ws

    def step(self, data: dict[str, torch.Tensor], polyak_due: bool) -> None:
        agent, opts = self.agent, self.agent.optimizers
        obs, next_obs = data["obs"], data["next_obs"]
        b, a_dim = obs.shape[0], self.act_dim
        ws = self.workspace(b)
        obs2 = ws["obs2"]
        obs2[:b].copy_(obs)
        obs2[b:].copy_(next_obs)
        # the actor on [s; s']: u = mu + sigma eps, a = tanh(u), log pi(a|s)
        hs = self.actor.forward(obs2)
        out = hs[-1]
        mean, raw = out[:, :a_dim], out[:, a_dim:]
        log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
        eps = ws["eps"]
        eps[:b].normal_()  # the reference's order: the noise of s, then of s'
        eps[b:].normal_()
        std = log_std.exp()
        u = torch.addcmul(mean, std, eps)
        act = torch.tanh(u)
        # log pi = sum_j [2 (u + softplus(-2u)) - eps^2/2 - log sigma] - d (log(2 pi)/2 + 2 log 2)
        t = torch.nn.functional.softplus(-2.0 * u).add_(u).mul_(2.0)
        t.sub_(eps.square().mul_(0.5)).sub_(log_std)
        log_prob = t.sum(1).sub_(a_dim * self.log_norm)
        logp, next_logp = log_prob[:b], log_prob[b:]
        alpha_loss = None
        if agent.auto_alpha:  # dL_alpha/dlog alpha = -mean(log pi + H*)
            g = self.flats["alpha"].grad
            torch.mean(logp, 0, keepdim=True, out=g)
            g.add_(agent.target_entropy).neg_()
            alpha_loss = self.log_alpha * g[0]
            self.flats["alpha"].adam(opts["alpha"], self.max_norm)
        alpha = self.log_alpha.exp()
        # the target: y = R + discount (1 - term) (min_k Q'_k(s', a') - alpha log pi(a'|s'))
        qn = self.target.forward(_cat(ws["x"], next_obs, act[b:]))[-1].squeeze(-1)
        next_q = qn.amin(0) if qn.shape[0] > 2 else torch.minimum(qn[0], qn[1])
        y = data["rewards"] + data["discounts"] * data["not_done"] * (next_q - alpha * next_logp)
        # the critics: L_Q = 1/2 sum_k mean (Q_k - y)^2
        q_loss, q_mean = self.critic_step(ws["x"], obs, data["actions"], y, 0.5,
                                          opts["critic"])
        # the actor: L_pi = mean(alpha log pi - min_k Q_k(s, a)), through the updated critics
        a1 = act[:b]
        hp = self.critic.forward(_cat(ws["x"], obs, a1))
        q_pi, k_min = hp[-1].squeeze(-1).min(0)
        dq = (self.k_index == k_min).to(torch.float32).mul_(-1.0 / b).unsqueeze(-1)
        da = self.critic.backward_input(hp, dq, self.obs_dim)  # dL_pi/da
        actor_loss = (alpha * logp - q_pi).mean()
        dout = ws["dout"]
        du = torch.addcmul(da * (1.0 - a1 * a1), a1, alpha * (2.0 / b), out=dout[:, :a_dim])
        dls = (du * std[:b]).mul_(eps[:b]).sub_(alpha / b)
        torch.mul(dls, (raw[:b] >= LOG_STD_MIN) & (raw[:b] <= LOG_STD_MAX), out=dout[:, a_dim:])
        self.actor.backward(hs, dout, b)
        self.flats["actor"].adam(opts["actor"], self.max_norm)
        if polyak_due:
            polyak_flat(agent.flat["q_target"], agent.flat["q"], agent.s.tau)
        values = [q_loss, actor_loss, alpha, q_mean, -logp.mean()]
        self.metrics.add(values if alpha_loss is None else [*values, alpha_loss])


class TD3Step(_Fast):
    """TD3's gradient step by hand (the module docstring's equations) on ``agent``'s networks
    (a ``TD3``, whose modules are flattened: ``agent.flat``)."""

    def __init__(self, agent: Any):
        self.agent, s = agent, agent.s
        self.max_norm = s.max_grad_norm
        self.obs_dim = agent.obs_dim
        self.flats = {"actor": FlatParams(agent.policy, agent.flat["policy"]),
                      "critic": FlatParams(agent.q, agent.flat["q"])}
        tanh = agent.policy.activation == "tanh"
        linears, target_linears = actor_linears(agent.policy), actor_linears(agent.policy_target)
        assert linears is not None and target_linears is not None
        self.actor = Mlp(linears, tanh, self.flats["actor"])
        self.actor_target = Mlp(target_linears, tanh, None)
        self.critic = Stacked(agent.q, self.flats["critic"])
        self.target = Stacked(agent.q_target, None)
        self.metrics = MetricSums(["q_loss", "q_mean", "actor_loss"])
        self._x: dict[int, torch.Tensor] = {}

    def step(self, data: dict[str, torch.Tensor], actor_due: bool) -> None:
        agent, s, opts = self.agent, self.agent.s, self.agent.optimizers
        obs, next_obs = data["obs"], data["next_obs"]
        b = obs.shape[0]
        x = self._x.get(b)
        if x is None:
            x = self._x[b] = torch.empty(b, self.obs_dim + agent.policy.act_dim)
        # y = R + discount (1 - term) min_k Q'_k(s', clip(mu'(s') + clip(eps, -c, c), -1, 1))
        mu_next = self.actor_target.forward(next_obs)[-1].tanh_()
        noise = torch.randn_like(mu_next).mul_(s.target_policy_noise).clamp_(
            -s.target_noise_clip, s.target_noise_clip)
        next_a = mu_next.add_(noise).clamp_(-1.0, 1.0)
        qn = self.target.forward(_cat(x, next_obs, next_a))[-1].squeeze(-1)
        next_q = qn.amin(0) if qn.shape[0] > 2 else torch.minimum(qn[0], qn[1])
        y = data["rewards"] + data["discounts"] * data["not_done"] * next_q
        # the critics: L_Q = sum_k mean (Q_k - y)^2
        q_loss, q_mean = self.critic_step(x, obs, data["actions"], y, 1.0, opts["critic"])
        self.metrics.add([q_loss, q_mean])
        if not actor_due:
            return
        # L_mu = -mean Q_1(s, mu(s)): dL/df = -(1/B) dQ_1/da (1 - mu^2)
        hs = self.actor.forward(obs)
        mu = hs[-1].tanh_()
        hp = self.critic.forward(_cat(x, obs, mu), first=1)
        actor_loss = hp[-1].mean().neg_()
        dq = torch.full((1, b, 1), -1.0 / b)
        da = self.critic.backward_input(hp, dq, self.obs_dim)
        self.actor.backward(hs, da.mul_(1.0 - mu * mu), b)
        self.flats["actor"].adam(opts["actor"], self.max_norm)
        polyak_flat(agent.flat["q_target"], agent.flat["q"], s.tau)
        polyak_flat(agent.flat["policy_target"], agent.flat["policy"], s.tau)
        self.metrics.add([actor_loss], at=2)


class DQNStep(_Fast):
    """DQN's gradient step by hand (the module docstring's equations) on ``agent``'s network
    (a ``DQN``, whose modules are flattened: ``agent.flat``)."""

    def __init__(self, agent: Any):
        self.agent, s = agent, agent.s
        self.max_norm = s.max_grad_norm
        self.flats = {"q": FlatParams(agent.policy, agent.flat["policy"])}
        tanh = agent.policy.activation == "tanh"
        linears, target_linears = actor_linears(agent.policy), actor_linears(agent.q_target)
        assert linears is not None and target_linears is not None
        self.q = Mlp(linears, tanh, self.flats["q"])
        self.target = Mlp(target_linears, tanh, None)
        self.metrics = MetricSums(["q_loss", "q_mean", "grad_norm"])
        self._obs2: dict[int, torch.Tensor] = {}

    def step(self, data: dict[str, torch.Tensor], _due: bool = False) -> None:
        s = self.agent.s
        obs, next_obs = data["obs"], data["next_obs"]
        b = obs.shape[0]
        next_q = self.target.forward(next_obs)[-1]
        if s.double_q:  # Q_phi once on [s; s']: the argmax of its s' half
            obs2 = self._obs2.get(b)
            if obs2 is None:
                obs2 = self._obs2[b] = torch.empty(2 * b, obs.shape[1])
            obs2[:b].copy_(obs)
            obs2[b:].copy_(next_obs)
            hs = self.q.forward(obs2)
            best = hs[-1][b:].argmax(1, keepdim=True)
            v_next = next_q.gather(1, best).squeeze(1)
        else:
            hs = self.q.forward(obs)
            v_next = next_q.amax(1)
        y = data["rewards"] + data["discounts"] * data["not_done"] * v_next
        index = data["actions"].long().unsqueeze(1)
        q = hs[-1][:b].gather(1, index).squeeze(1)
        d = q - y
        if s.loss == "huber":  # d^2/2 inside |d| < 1, |d| - 1/2 outside
            ad = d.abs()
            loss = torch.where(ad < 1.0, 0.5 * d * d, ad - 0.5).mean()
            g = d.clamp(-1.0, 1.0).div_(b)
        else:
            loss = d.square().mean()
            g = d.mul(2.0 / b)
        dout = torch.zeros(b, hs[-1].shape[1]).scatter_(1, index, g.unsqueeze(1))
        self.q.backward(hs, dout, b)
        norm = self.flats["q"].adam(self.agent.optimizers["q"], self.max_norm, want_norm=True)
        assert norm is not None
        self.metrics.add([loss, q.mean(), norm])
