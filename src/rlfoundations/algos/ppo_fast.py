"""PPO's update for a Gaussian MLP policy and an MLP critic, with the backward pass by hand.

The same update as ``PPO.learn``'s autograd path (the reference; ``tests/test_ppo_fast.py``
compares the two on losses, gradients and parameters, on every network shape the shipped
presets build), arranged for the CPU:

- the policy mean mu_theta and the critic V_phi have the same hidden sizes, so they are
  stacked along a leading axis of 2 and each layer is one batched matmul (``baddbmm``):

      h_0 = s,   h_k = act(h_{k-1} W_k + b_k)   (k = 1..L),   out = h_L W_{L+1} + b_{L+1}

  W_k of shape (2, n_{k-1}, n_k); the critic's output layer is padded from 1 to act_dim
  columns that stay exactly 0 (their gradient is 0 and Adam never moves them), and
  out[1, :, 0] is V;
- all parameters live in one flat buffer, so the gradient norm, the clipping scale and Adam
  are each one kernel over all of them;
- no autograd graph: the gradient of the loss below is written out (B the minibatch size,
  A the advantages, r = exp(log pi - log pi_old), z = (a - mu) e^{-log sigma}):

      L = - mean min(r A, clip(r, 1-eps, 1+eps) A) + c_v mean (V - R)^2 - c_e H

      dL/dlog pi_i    = -(1/B) A_i r_i [r_i A_i <= clip(r_i) A_i]   (the min's active branch)
      dL/dmu_ij       = dL/dlog pi_i  z_ij e^{-log sigma_j}
      dL/dlog sigma_j = sum_i dL/dlog pi_i (z_ij^2 - 1) - c_e
      dL/dV_i         = (2 c_v / B)(V_i - R_i)         (times [|V_i - V_old,i| <= eps_v]
                                                         with value clipping)

  and then each layer's backward (dW_k = h_{k-1}^T dh_k, db_k = sum_i dh_k, dh_{k-1} =
  dh_k W_k^T times act'(h_{k-1})). Where r lies inside the clip range both branches of the
  min are equal and either gives the gradient above, as autograd's split between them does.

Why by hand: at the RL Zoo's MuJoCo settings (minibatch 64, two 256-256 MLPs) most of an
eager autograd step's time is not the arithmetic but per-op dispatch, the graph and the
optimizer's bookkeeping, and this path leaves those out. ``benchmarks/ppo_update.py``
measures each part and both paths (and torch.compile, which was slower); the figures, with
their machine and date, are in docs/benchmarks.md. No library provides a fused PPO step for
the CPU.

The module networks stay the owners of the parameters: ``load`` copies them in at the start
of an update and ``store`` copies them back at its end (142k floats at the Zoo's HalfCheetah
size), and Adam's moments are handed to and from ``torch.optim.Adam``'s state for
checkpoints, so a checkpoint does not depend on which path wrote it.

``unsupported`` says which networks this path implements, checking every module's exact
type; PPO takes the reference for any other, with ``fast_update=False``, and while
``rlfoundations.reference.forced()`` (``RLF_REFERENCE=1``, ``reference_paths()``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from rlfoundations import reference
from rlfoundations.advantages import normalize
from rlfoundations.algos.ppo_common import EpochStats, RolloutTensors, target_kl_exceeded
from rlfoundations.nn import ACTIVATIONS, LOG_2PI, GaussianPolicy, ValueNetwork

ParamLocator = Callable[[dict[str, torch.Tensor]], torch.Tensor]
"""From the stacked tensors (``StackedActorCritic.views`` of a flat buffer: the parameters,
the gradient or one of Adam's moments) to the part that holds one module parameter, in that
parameter's own shape."""


def linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


def unsupported(policy: nn.Module, value: nn.Module | None, settings: Any) -> str | None:
    """Why this path cannot run these networks and settings (None: it can): the networks
    (``unsupported_networks``), or a learning rate of the critic's own."""
    why = unsupported_networks(policy, value)
    if why is None and settings.vf_lr is not None and settings.vf_lr != settings.lr:
        why = "the critic has its own learning rate"
    return why


def unsupported_networks(policy: nn.Module, value: nn.Module | None) -> str | None:
    """Why this path does not compute these networks (None: it does).

    It computes exactly a ``GaussianPolicy`` and a separate ``ValueNetwork`` (those classes,
    not subclasses, whose ``forward`` it cannot know), each an ``nn.Sequential`` of
    ``nn.Linear`` layers with biases and, between them, the activation that
    ``policy.activation`` names (``nn.ReLU`` or ``nn.Tanh``) in both networks, with the same
    hidden sizes, float32 parameters on the CPU. Every module's exact type is checked, so a
    LayerNorm, a wrapper, another activation in the critic or a subclass with its own
    ``forward`` is refused, never skipped.
    """
    why = _not_the_classes(policy, value)
    if why is not None:
        return why
    assert isinstance(policy, GaussianPolicy) and isinstance(value, ValueNetwork)
    activation = ACTIVATIONS.get(policy.activation)
    if activation is None:
        return f"activation {policy.activation!r}"
    for name, net, n_out in (("the policy mean", policy.mean_net, policy.act_dim),
                             ("the critic", value.net, 1)):
        why = _not_a_plain_mlp(name, net, activation, policy.obs_dim, n_out)
        if why is not None:
            return why
    pl, vl = linears(policy.mean_net), linears(value.net)
    if [m.out_features for m in pl[:-1]] != [m.out_features for m in vl[:-1]]:
        return "the policy and the critic have different hidden sizes"
    if any(p.dtype != torch.float32 or p.device.type != "cpu"
           for p in (*policy.parameters(), *value.parameters())):
        return "the parameters are not float32 on the CPU"
    return None


def _not_the_classes(policy: nn.Module, value: nn.Module | None) -> str | None:
    """Why these are not exactly a GaussianPolicy and a ValueNetwork of its own (None: they
    are)."""
    if not isinstance(policy, GaussianPolicy):
        return "the policy is not Gaussian"
    if not isinstance(value, ValueNetwork):
        return "no separate critic"
    for module in (policy, value):
        if type(module) not in (GaussianPolicy, ValueNetwork):
            return (f"{type(module).__name__} is a subclass, whose computation this path "
                    "cannot know")
    if {id(p) for p in policy.parameters()} & {id(p) for p in value.parameters()}:
        return "no separate critic: it shares the policy's trunk"
    return None


def _not_a_plain_mlp(name: str, net: nn.Module, activation: type[nn.Module], n_in: int,
                     n_out: int) -> str | None:
    """Why ``net`` is not Linear, ``activation``, Linear, ..., Linear from ``n_in`` to
    ``n_out`` features, each module of exactly that type (None: it is)."""
    if type(net) is not nn.Sequential:
        return f"{name} is a {type(net).__name__}, not an nn.Sequential"
    modules = list(net)
    width = n_in
    for i, m in enumerate(modules):
        want = nn.Linear if i % 2 == 0 else activation
        if type(m) is not want:
            return (f"{name}'s layer {i} is a {type(m).__name__}, where this path computes "
                    f"{want.__name__}")
        if isinstance(m, nn.Linear):
            if m.bias is None or m.in_features != width:
                return f"{name}'s layer {i} is not a Linear layer with a bias from {width} inputs"
            width = m.out_features
    if len(modules) % 2 == 0:
        return f"{name} does not end with a Linear layer"
    if width != n_out:
        return f"{name} has {width} outputs, not {n_out}"
    return None


def adam_step(param: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor,
              exp_avg_sq: torch.Tensor, step: torch.Tensor, lr: float, *,
              betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
    """Adam (Kingma and Ba 2015) on one tensor, in place, as torch.optim.Adam does it:

        k <- k + 1,   m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2
        theta <- theta - lr (m / (1 - b1^k)) / (sqrt(v / (1 - b2^k)) + eps)

    through ``torch._fused_adam_``, the kernel behind ``torch.optim.Adam(fused=True)``,
    without the optimizer's per-step Python bookkeeping (most of a fused step's cost at the
    Zoo's sizes; ``benchmarks/ppo_update.py``). It is private: if this torch lacks it or it
    refuses the call, the same formula runs in public ops (``adam_step_reference``; a test
    checks that they agree) from then on, and ``rlfoundations.reference.fell_back`` says so
    once (a warning, and the reason in the run's summary.json).
    """
    global _FUSED
    if _FUSED:
        why = _fused_adam_step(param, grad, exp_avg, exp_avg_sq, step, lr, betas=betas, eps=eps)
        if why is None:
            return
        _FUSED = False
        reference.fell_back("fused Adam", why)
    adam_step_reference(param, grad, exp_avg, exp_avg_sq, step, lr, betas=betas, eps=eps)


_FUSED = True
"""Whether ``adam_step`` tries ``torch._fused_adam_``: False once it was missing or refused."""


def _fused_adam_step(param: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor,
                     exp_avg_sq: torch.Tensor, step: torch.Tensor, lr: float, *,
                     betas: tuple[float, float], eps: float) -> str | None:
    """``adam_step`` through the private kernel; why it could not (None: it did)."""
    kernel = getattr(torch, "_fused_adam_", None)
    if kernel is None:
        return f"torch {torch.__version__} has no torch._fused_adam_"
    step += 1
    try:
        kernel([param], [grad], [exp_avg], [exp_avg_sq], [], [step], lr=lr, beta1=betas[0],
               beta2=betas[1], weight_decay=0.0, eps=eps, amsgrad=False, maximize=False)
    except (RuntimeError, TypeError) as e:
        step -= 1
        return f"torch._fused_adam_ refused the call: {e}"
    return None


def adam_step_reference(param: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor,
                        exp_avg_sq: torch.Tensor, step: torch.Tensor, lr: float, *,
                        betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
    """``adam_step`` in public torch ops (the formula in its docstring)."""
    b1, b2 = betas
    step += 1
    k = float(step)
    exp_avg.mul_(b1).add_(grad, alpha=1.0 - b1)
    exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
    denom = (exp_avg_sq / (1.0 - b2 ** k)).sqrt_().add_(eps)
    param.addcdiv_(exp_avg, denom, value=-lr / (1.0 - b1 ** k))


def _locator(key: str, net: int = 0, cols: int = 0) -> ParamLocator:
    """Where a module parameter sits in the stacked tensors: log_std itself, a weight as
    ``w[net, :, :cols].T`` (the module's (out, in) layout), a bias as ``b[net, 0, :cols]``."""
    if key == "log_std":
        return lambda d: d[key]
    if key.startswith("w"):
        return lambda d: d[key][net, :, :cols].T
    return lambda d: d[key][net, 0, :cols]


class StackedActorCritic:
    """The policy mean and the critic as one stacked network over a flat buffer; the PPO
    loss's gradient by hand (see the module docstring). The networks must be ones this path
    computes (``unsupported_networks``; a TypeError otherwise)."""

    def __init__(self, policy: GaussianPolicy, value: ValueNetwork):
        why = unsupported_networks(policy, value)
        if why is not None:
            raise TypeError(f"StackedActorCritic cannot compute these networks: {why}")
        pl, vl = linears(policy.mean_net), linears(value.net)
        self.act_dim, self.tanh = policy.act_dim, policy.activation == "tanh"
        sizes = [policy.obs_dim] + [m.out_features for m in pl]
        self.depth = len(pl)
        self.shapes: dict[str, tuple[int, ...]] = {"log_std": (self.act_dim,)}
        for k in range(1, self.depth + 1):
            self.shapes[f"w{k}"] = (2, sizes[k - 1], sizes[k])
            self.shapes[f"b{k}"] = (2, 1, sizes[k])
        n = sum(math.prod(sh) for sh in self.shapes.values())
        self.flat, self.grad = torch.zeros(n), torch.zeros(n)
        self.exp_avg, self.exp_avg_sq = torch.zeros(n), torch.zeros(n)
        self.step_count = torch.zeros(())  # float32, as torch.optim.Adam keeps it on the CPU
        self.p, self.g = self.views(self.flat), self.views(self.grad)
        self._dout: dict[int, torch.Tensor] = {}
        self.param_locators: list[tuple[torch.Tensor, ParamLocator]] = [
            (policy.log_std, _locator("log_std"))]
        """Each module parameter, in [*policy.parameters(), *value.parameters()] order, and
        where it sits in the stacked tensors."""
        for i, layers in ((0, pl), (1, vl)):  # 0 the policy mean, 1 the critic
            for k, lin in enumerate(layers, start=1):
                cols = lin.out_features  # 1 for the critic's output layer
                self.param_locators.append((lin.weight, _locator(f"w{k}", i, cols)))
                self.param_locators.append((lin.bias, _locator(f"b{k}", i, cols)))

    def views(self, buf: torch.Tensor) -> dict[str, torch.Tensor]:
        """``buf`` (a flat buffer of this layout) as the stacked tensors: log_std (act_dim,),
        w_k (2, n_{k-1}, n_k), b_k (2, 1, n_k)."""
        out, i = {}, 0
        for key, shape in self.shapes.items():
            size = math.prod(shape)
            out[key] = buf[i:i + size].view(shape)
            i += size
        return out

    # ------------------------------------------------------------- module <-> buffer
    @torch.no_grad()
    def load(self) -> None:
        """The modules' parameters into the buffer."""
        for param, locate in self.param_locators:
            locate(self.p).copy_(param)

    @torch.no_grad()
    def store(self) -> None:
        """The buffer back into the modules' parameters."""
        for param, locate in self.param_locators:
            param.copy_(locate(self.p))

    def load_adam(self, optimizer: torch.optim.Optimizer) -> None:
        """Adam's moments and step count from ``optimizer``'s state (zeros when it has none)."""
        m, v = self.views(self.exp_avg), self.views(self.exp_avg_sq)
        self.exp_avg.zero_()
        self.exp_avg_sq.zero_()
        self.step_count.zero_()
        for param, locate in self.param_locators:
            state = optimizer.state.get(param)
            if state:
                locate(m).copy_(state["exp_avg"])
                locate(v).copy_(state["exp_avg_sq"])
                self.step_count.fill_(float(state["step"]))

    def store_adam(self, optimizer: torch.optim.Optimizer) -> None:
        """Adam's moments and step count into ``optimizer``'s state, as its own step leaves
        them, so that ``optimizer.state_dict()`` checkpoints this path too."""
        if float(self.step_count) == 0:
            return
        m, v = self.views(self.exp_avg), self.views(self.exp_avg_sq)
        for param, locate in self.param_locators:
            optimizer.state[param] = {"step": self.step_count.clone(),
                                      "exp_avg": locate(m).clone().contiguous(),
                                      "exp_avg_sq": locate(v).clone().contiguous()}

    # ----------------------------------------------------------------- the maths
    def forward(self, obs: torch.Tensor) -> list[torch.Tensor]:
        """[h_0, h_1, ..., h_L, out] for both networks, each (2, B, .); out[0] is the policy
        mean (B, act_dim), out[1, :, 0] the critic's V (B,)."""
        hs = [obs.unsqueeze(0).expand(2, *obs.shape)]
        for k in range(1, self.depth):
            h = torch.baddbmm(self.p[f"b{k}"], hs[-1], self.p[f"w{k}"])
            hs.append(h.tanh_() if self.tanh else h.relu_())
        hs.append(torch.baddbmm(self.p[f"b{self.depth}"], hs[-1], self.p[f"w{self.depth}"]))
        return hs

    @torch.no_grad()
    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log pi(a|s) (B,), as GaussianPolicy.log_prob_entropy computes it."""
        return self._log_prob(self.forward(obs)[-1][0], actions)[0]

    def _log_prob(self, mean: torch.Tensor, actions: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log pi(a|s), z, z^2, e^{-log sigma})."""
        log_std = self.p["log_std"]
        inv_std = torch.exp(-log_std)
        z = (actions - mean) * inv_std
        zz = z * z
        log_prob = -0.5 * zz.sum(1) - (log_std.sum() + 0.5 * self.act_dim * LOG_2PI)
        return log_prob, z, zz, inv_std

    def loss_and_grad(self, mb: RolloutTensors, *, clip: float, clip_vf: float | None,
                      vf_coef: float, ent_coef: float) -> tuple[torch.Tensor, ...]:
        """(loss, pg_loss, value_loss, entropy, log_ratio, ratio) on the minibatch ``mb``
        (its advantages as the loss takes them, normalized or not), with dloss/dtheta
        written into ``self.grad``. No tensor here requires grad (the buffer is not a
        Parameter), so autograd records nothing without a no_grad context's cost."""
        b = mb.obs.shape[0]
        hs = self.forward(mb.obs)
        out = hs[-1]
        mean, v = out[0], out[1, :, 0]
        log_prob, z, zz, inv_std = self._log_prob(mean, mb.actions)
        log_ratio = log_prob - mb.old_log_prob
        ratio = torch.exp(log_ratio)
        surr1 = ratio * mb.advantages
        surr2 = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * mb.advantages
        pg_loss = -torch.minimum(surr1, surr2).mean()
        if clip_vf is None:
            dv = v - mb.returns
            dv_mask = None
        else:
            diff = v - mb.old_values
            dv = mb.old_values + torch.clamp(diff, -clip_vf, clip_vf) - mb.returns
            dv_mask = diff.abs() <= clip_vf
        value_loss = (dv * dv).mean()
        log_std = self.p["log_std"]
        entropy = (log_std + 0.5 * (1.0 + LOG_2PI)).sum()
        loss = pg_loss + vf_coef * value_loss - ent_coef * entropy
        # the backward pass
        g = self.g
        dlogp = torch.where(surr1 <= surr2, surr1, 0.0).mul_(-1.0 / b)
        dout = self._dout.get(b)
        if dout is None:  # per minibatch size; only dout[0] and dout[1, :, 0] are written,
            dout = self._dout[b] = torch.zeros_like(out)  # the padding stays 0
        torch.mul(z, dlogp[:, None] * inv_std, out=dout[0])
        dvalue = dv * (2.0 * vf_coef / b)
        dout[1, :, 0] = dvalue if dv_mask is None else dvalue * dv_mask
        torch.sub(dlogp @ zz, dlogp.sum() + ent_coef, out=g["log_std"])
        dh = dout
        for k in range(self.depth, 0, -1):
            h_in = hs[k - 1]
            torch.bmm(h_in.transpose(1, 2), dh, out=g[f"w{k}"])
            torch.sum(dh, 1, keepdim=True, out=g[f"b{k}"])
            if k > 1:
                dh = torch.bmm(dh, self.p[f"w{k}"].transpose(1, 2))
                dh = activation_backward(dh, h_in, self.tanh)
        return loss, pg_loss, value_loss, entropy, log_ratio, ratio


def activation_backward(dh: torch.Tensor, h: torch.Tensor, tanh: bool) -> torch.Tensor:
    """dL/d(pre-activation) from dL/dh and the activation's output h:
    relu: dh [h > 0];  tanh: dh (1 - h^2).

    Through ATen's own backward kernels (``torch.ops.aten.threshold_backward`` and
    ``tanh_backward``, what autograd calls), one pass each instead of the formula's two or
    three (a measurable part of a Zoo-size step; ``benchmarks/ppo_update.py``); where they
    are missing, the formula (``activation_backward_reference``; a test compares the two).
    """
    try:
        if tanh:
            return torch.ops.aten.tanh_backward(dh, h)
        return torch.ops.aten.threshold_backward(dh, h, 0)
    except (AttributeError, RuntimeError):  # pragma: no cover - a torch without them
        return activation_backward_reference(dh, h, tanh)


def activation_backward_reference(dh: torch.Tensor, h: torch.Tensor, tanh: bool
                                  ) -> torch.Tensor:
    return dh * (1.0 - h * h) if tanh else dh * (h > 0)


def ppo_epochs(net: StackedActorCritic, data: RolloutTensors, s: Any, clip: float, lr: float,
               generator: torch.Generator | None, n_epochs: int) -> EpochStats:
    """``n_epochs`` passes of minibatch steps over one rollout ``data``, as ``PPO._epochs``,
    the reference loop, takes them: the same shuffles from ``generator``, the same clipping
    of the gradient norm, the same early stop (``target_kl_exceeded``, after the step)."""
    m = len(data)
    d_o, d_a = data.obs.shape[1], data.actions.shape[1]
    # one table, so a minibatch is one gather and then column views
    table = torch.cat([data.obs, data.actions,
                       torch.stack([data.old_log_prob, data.advantages, data.returns,
                                    data.old_values], 1)], 1)
    per_epoch = -(-m // s.batch_size)
    # one row of numbers a step: the six metrics and the gradient norm, summed at the end
    record = torch.zeros(n_epochs * per_epoch, 7)
    steps = 0
    stopped = False
    grad, max_norm = net.grad, s.max_grad_norm
    i_lp, i_adv = d_o + d_a, d_o + d_a + 1
    for _ in range(n_epochs):
        shuffled = table[torch.randperm(m, generator=generator)]
        for start in range(0, m, s.batch_size):
            rows = shuffled[start:start + s.batch_size]
            mb_adv = rows[:, i_adv]
            if s.normalize_advantage:
                mb_adv = normalize(mb_adv)
            mb = RolloutTensors(rows[:, :d_o], rows[:, d_o:i_lp], rows[:, i_lp], mb_adv,
                                rows[:, i_adv + 1], rows[:, i_adv + 2])
            loss, pg_loss, value_loss, entropy, log_ratio, ratio = net.loss_and_grad(
                mb, clip=clip, clip_vf=s.clip_range_vf, vf_coef=s.vf_coef, ent_coef=s.ent_coef)
            norm = torch.linalg.vector_norm(grad)
            if max_norm is not None:  # torch.nn.utils.clip_grad_norm_'s rule
                grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
            adam_step(net.flat, grad, net.exp_avg, net.exp_avg_sq, net.step_count, lr,
                      eps=s.adam_eps)
            r1 = ratio - 1.0
            approx_kl = (r1 - log_ratio).mean()
            clip_fraction = (r1.abs() > clip).float().mean()
            torch.stack([loss, pg_loss, value_loss, entropy, approx_kl, clip_fraction, norm],
                        out=record[steps])
            steps += 1
            stopped = target_kl_exceeded(approx_kl, s.target_kl)
            if stopped:
                break
        if stopped:
            break
    sums = record[:steps].sum(0)
    return EpochStats(sums[:6], float(sums[6]), steps, stopped)
