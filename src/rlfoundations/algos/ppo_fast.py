"""PPO's update for a Gaussian MLP policy and an MLP critic, with the backward pass by hand.

The same update as ``PPO.learn``'s autograd path (the reference; ``tests/test_ppo_fast.py``
compares the two on losses, gradients and parameters), arranged for the CPU:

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

Why by hand: at the RL Zoo's MuJoCo settings (minibatch 64, two 256-256 MLPs) an eager
autograd step cost 3 to 4.5 ms on one core of an AVX-512 Xeon, of which 0.36 ms is
arithmetic; the rest is per-op dispatch, the graph and the optimizer's bookkeeping
(benchmarks/ppo_update.py). This path took 1.5 ms there; on an AVX2 AMD EPYC, whose matmuls
run at half the speed, 1.3 to 2.4 ms against Stable-Baselines3's 5 to 6 ms
(docs/benchmarks.md). No library provides a fused PPO step for the CPU (torch.compile
measured slower here).

The module networks stay the owners of the parameters: ``load`` copies them in at the start
of an update and ``store`` copies them back at its end (142k floats, microseconds), and
Adam's moments are handed to and from ``torch.optim.Adam``'s state for checkpoints, so a
checkpoint does not depend on which path wrote it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from rlfoundations.advantages import normalize
from rlfoundations.nn import LOG_2PI, GaussianPolicy, ValueNetwork

View = Callable[[dict[str, torch.Tensor]], torch.Tensor]


def linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


def unsupported(policy: nn.Module, value: nn.Module | None, settings: Any) -> str | None:
    """Why this path cannot run these networks and settings (None: it can)."""
    if not isinstance(policy, GaussianPolicy):
        return "the policy is not Gaussian"
    if not isinstance(value, ValueNetwork):
        return "no separate critic"
    if {id(p) for p in policy.parameters()} & {id(p) for p in value.parameters()}:
        return "no separate critic: it shares the policy's trunk"
    pl, vl = linears(policy.mean_net), linears(value.net)
    if [m.out_features for m in pl[:-1]] != [m.out_features for m in vl[:-1]]:
        return "the policy and the critic have different hidden sizes"
    if len(list(policy.mean_net)) != 2 * len(pl) - 1 or len(list(value.net)) != 2 * len(vl) - 1:
        return "the networks are not plain MLPs"
    if policy.activation not in ("relu", "tanh"):
        return f"activation {policy.activation!r}"
    if settings.vf_lr is not None and settings.vf_lr != settings.lr:
        return "the critic has its own learning rate"
    return None


def adam_step(param: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor,
              exp_avg_sq: torch.Tensor, step: torch.Tensor, lr: float,
              betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
    """Adam (Kingma and Ba 2015) on one tensor, in place, as torch.optim.Adam does it:

        k <- k + 1,   m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2
        theta <- theta - lr (m / (1 - b1^k)) / (sqrt(v / (1 - b2^k)) + eps)

    through ``torch._fused_adam_``, the kernel behind ``torch.optim.Adam(fused=True)``,
    without the optimizer's per-step Python bookkeeping (about 2/3 of a fused step's cost
    at this size). It is private: if this torch lacks it or refuses the call, the same
    formula runs in public ops (``adam_step_reference``; a test checks that they agree).
    """
    global _FUSED
    if _FUSED:
        try:
            step += 1
            torch._fused_adam_([param], [grad], [exp_avg], [exp_avg_sq], [], [step], lr=lr,
                               beta1=betas[0], beta2=betas[1], weight_decay=0.0, eps=eps,
                               amsgrad=False, maximize=False)
            return
        except (AttributeError, RuntimeError, TypeError):
            step -= 1
            _FUSED = False
    adam_step_reference(param, grad, exp_avg, exp_avg_sq, step, lr, betas, eps)


_FUSED = hasattr(torch, "_fused_adam_")


def adam_step_reference(param: torch.Tensor, grad: torch.Tensor, exp_avg: torch.Tensor,
                        exp_avg_sq: torch.Tensor, step: torch.Tensor, lr: float,
                        betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
    """``adam_step`` in public torch ops (the formula in its docstring)."""
    b1, b2 = betas
    step += 1
    k = float(step)
    exp_avg.mul_(b1).add_(grad, alpha=1.0 - b1)
    exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
    denom = (exp_avg_sq / (1.0 - b2 ** k)).sqrt_().add_(eps)
    param.addcdiv_(exp_avg, denom, value=-lr / (1.0 - b1 ** k))


def _slot(key: str, net: int = 0, cols: int = 0) -> View:
    """Where a module parameter sits in the stacked views: log_std itself, a weight as
    ``w[net, :, :cols].T`` (the module's (out, in) layout), a bias as ``b[net, 0, :cols]``."""
    if key == "log_std":
        return lambda d: d[key]
    if key.startswith("w"):
        return lambda d: d[key][net, :, :cols].T
    return lambda d: d[key][net, 0, :cols]


class StackedActorCritic:
    """The policy mean and the critic as one stacked network over a flat buffer; the PPO
    loss's gradient by hand (see the module docstring)."""

    def __init__(self, policy: GaussianPolicy, value: ValueNetwork):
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
        # each module parameter and where it sits in the stacked layout
        self.places: list[tuple[torch.Tensor, View]] = [(policy.log_std, _slot("log_std"))]
        for i, layers in ((0, pl), (1, vl)):  # 0 the policy mean, 1 the critic
            for k, lin in enumerate(layers, start=1):
                cols = lin.out_features  # 1 for the critic's output layer
                self.places.append((lin.weight, _slot(f"w{k}", i, cols)))
                self.places.append((lin.bias, _slot(f"b{k}", i, cols)))

    def views(self, buf: torch.Tensor) -> dict[str, torch.Tensor]:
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
        for param, place in self.places:
            place(self.p).copy_(param)

    @torch.no_grad()
    def store(self) -> None:
        """The buffer back into the modules' parameters."""
        for param, place in self.places:
            param.copy_(place(self.p))

    def load_adam(self, optimizer: torch.optim.Optimizer) -> None:
        """Adam's moments and step count from ``optimizer``'s state (zeros when it has none)."""
        m, v = self.views(self.exp_avg), self.views(self.exp_avg_sq)
        self.exp_avg.zero_()
        self.exp_avg_sq.zero_()
        self.step_count.zero_()
        for param, place in self.places:
            state = optimizer.state.get(param)
            if state:
                place(m).copy_(state["exp_avg"])
                place(v).copy_(state["exp_avg_sq"])
                self.step_count.fill_(float(state["step"]))

    def store_adam(self, optimizer: torch.optim.Optimizer) -> None:
        """Adam's moments and step count into ``optimizer``'s state, as its own step leaves
        them, so that ``optimizer.state_dict()`` checkpoints this path too."""
        if float(self.step_count) == 0:
            return
        m, v = self.views(self.exp_avg), self.views(self.exp_avg_sq)
        for param, place in self.places:
            optimizer.state[param] = {"step": self.step_count.clone(),
                                      "exp_avg": place(m).clone().contiguous(),
                                      "exp_avg_sq": place(v).clone().contiguous()}

    # ----------------------------------------------------------------- the maths
    def forward(self, obs: torch.Tensor) -> list[torch.Tensor]:
        """[h_0, h_1, ..., h_L, out] for both networks, each (2, B, .)."""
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

    @torch.no_grad()
    def values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward(obs)[-1][1, :, 0]

    def _log_prob(self, mean: torch.Tensor, actions: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log pi(a|s), z, z^2, e^{-log sigma})."""
        log_std = self.p["log_std"]
        inv_std = torch.exp(-log_std)
        z = (actions - mean) * inv_std
        zz = z * z
        log_prob = -0.5 * zz.sum(1) - (log_std.sum() + 0.5 * self.act_dim * LOG_2PI)
        return log_prob, z, zz, inv_std

    def loss_and_grad(self, obs: torch.Tensor, actions: torch.Tensor, old_log_prob: torch.Tensor,
                      advantages: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor,
                      clip: float, clip_vf: float | None, vf_coef: float, ent_coef: float,
                      ) -> tuple[torch.Tensor, ...]:
        """(loss, pg_loss, value_loss, entropy, log_ratio, ratio) on one minibatch, with
        dloss/dtheta written into ``self.grad``. No tensor here requires grad (the buffer is
        not a Parameter), so autograd records nothing without a no_grad context's cost."""
        b = obs.shape[0]
        hs = self.forward(obs)
        out = hs[-1]
        mean, v = out[0], out[1, :, 0]
        log_prob, z, zz, inv_std = self._log_prob(mean, actions)
        log_ratio = log_prob - old_log_prob
        ratio = torch.exp(log_ratio)
        surr1 = ratio * advantages
        surr2 = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages
        pg_loss = -torch.minimum(surr1, surr2).mean()
        if clip_vf is None:
            dv = v - returns
            dv_mask = None
        else:
            diff = v - old_values
            dv = old_values + torch.clamp(diff, -clip_vf, clip_vf) - returns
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
    ``tanh_backward``, what autograd calls), one pass each instead of the two or three of
    the formula, which cost 10% of a Zoo-size step; where they are missing, the formula
    (``activation_backward_reference``; a test compares the two).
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


def ppo_epochs(net: StackedActorCritic, obs: torch.Tensor, actions: torch.Tensor,
               old_log_prob: torch.Tensor, adv: torch.Tensor, ret: torch.Tensor,
               old_values: torch.Tensor, s: Any, clip: float, lr: float,
               generator: torch.Generator | None, n_epochs: int
               ) -> tuple[torch.Tensor, float, int]:
    """``n_epochs`` passes of minibatch steps over one rollout, as ``PPO._epochs``, the
    reference loop, takes them (the same shuffles from ``generator``, the same clipping of
    the gradient norm, the same early stop on the target KL): (sums of loss, pg_loss,
    value_loss, entropy, approx_kl, clip_fraction; the sum of gradient norms; steps)."""
    m = len(obs)
    d_o, d_a = obs.shape[1], actions.shape[1]
    # one table, so a minibatch is one gather and then column views
    table = torch.cat([obs, actions, torch.stack([old_log_prob, adv, ret, old_values], 1)], 1)
    per_epoch = -(-m // s.batch_size)
    # one row of numbers a step: the six metrics and the gradient norm, summed at the end
    record = torch.zeros(n_epochs * per_epoch, 7)
    steps = 0
    grad, max_norm = net.grad, s.max_grad_norm
    i_lp, i_adv = d_o + d_a, d_o + d_a + 1
    for _ in range(n_epochs):
        shuffled = table[torch.randperm(m, generator=generator)]
        for start in range(0, m, s.batch_size):
            rows = shuffled[start:start + s.batch_size]
            mb_adv = rows[:, i_adv]
            if s.normalize_advantage:
                mb_adv = normalize(mb_adv)
            loss, pg_loss, value_loss, entropy, log_ratio, ratio = net.loss_and_grad(
                rows[:, :d_o], rows[:, d_o:i_lp], rows[:, i_lp], mb_adv, rows[:, i_adv + 1],
                rows[:, i_adv + 2], clip, s.clip_range_vf, s.vf_coef, s.ent_coef)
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
            if s.target_kl is not None and approx_kl.item() > 1.5 * s.target_kl:
                break
        else:
            continue
        break  # the target KL was exceeded: no more epochs
    sums = record[:steps].sum(0)
    return sums[:6], float(sums[6]), steps
