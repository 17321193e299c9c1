"""RL fine-tuning on the token MDP: the lesson's REINFORCE, with the reward model as reward.

The MDP: state s_t = (x, y_<t), the prompt and the tokens so far; action a_t = y_t, the next
token; the transition appends it (deterministic, nothing to differentiate through, 71.5);
an episode is one completion, ending at EOS (terminated) or at max_len tokens (truncated).
Reward, per token t of a completion of n tokens:

    r_t = - beta k_t  +  [t = n - 1] r_phi(x, y)

with k_t a per-token estimate of KL(pi_theta(.|s_t) || pi_ref(.|s_t)) at the sampled token:

    k1 = log pi_theta(a_t|s_t) - log pi_ref(a_t|s_t)
    k3 = (rho_t - 1) - log rho_t,   rho_t = pi_ref(a_t|s_t) / pi_theta(a_t|s_t)

Both have expectation KL(pi_theta(.|s_t) || pi_ref(.|s_t)) under a_t ~ pi_theta, so either
estimates the KL of the whole completion, sum_t E k_t = KL(pi_theta(y|x) || pi_ref(y|x)).
The reward uses k1 by default: held fixed (detached) inside REINFORCE, its score-function
gradient is the exact gradient of E[r_phi] - beta KL, because the term it leaves out,
E[grad k1] = E[grad log pi_theta] = 0. k3 is >= 0 and lower in variance, but the term it
leaves out, E[(1 - rho_t) grad log pi_theta] = sum_a (pi_theta - pi_ref) grad log pi_theta,
is not 0: as a detached reward it biases the gradient. KL is *reported* exactly, since the
vocabulary is small: sum_t sum_a pi_theta(a|s_t) log(pi_theta(a|s_t) / pi_ref(a|s_t)) along
the sampled prefixes (its expectation is the sequence KL, with no sampling noise per state).

Returns G_t = sum_{k=0}^{n-1-t} gamma^k r_{t+k} (``rlfoundations.advantages.discounted_cumsum``
on the (T, N) rewards), advantages A_t = G_t - b with a baseline b that does not depend on
the completion's own tokens:

    none    b = 0
    mean    b = mean of G_0 over the batch (includes the completion itself: a small bias)
    rloo    b_i = 1/(k-1) sum_{j != i} G_0^{(j)} over the other k - 1 completions of the same
            prompt (REINFORCE leave-one-out, Kool et al. 2019; TRL's RLOO), no bias

and the update minimises the lesson's loss, summed over time and averaged over completions,

    L(theta) = - 1/N sum_i sum_t log pi_theta(a_t|s_t) A_t

or (``update="ppo"``) ``ppo_epochs`` steps on PPO's clipped surrogate with the same
advantages and ratios pi_theta / pi_theta_old, scaled to the same sum over tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rlfoundations.advantages import discounted_cumsum
from rlfoundations.losses import clipped_surrogate
from rlfoundations.rlhf.language import Language, lengths
from rlfoundations.rlhf.model import RewardModel, TinyLM, as_tensors
from rlfoundations.rlhf.preferences import gold_score
from rlfoundations.rlhf.settings import RLHFSettings
from rlfoundations.stats import gradient_stats

BASELINES = ("none", "mean", "rloo")


def kl_k1(logp: torch.Tensor, logp_ref: torch.Tensor) -> torch.Tensor:
    """k1 = log pi_theta(a|s) - log pi_ref(a|s), elementwise."""
    return logp - logp_ref


def kl_k3(logp: torch.Tensor, logp_ref: torch.Tensor) -> torch.Tensor:
    """k3 = (rho - 1) - log rho, rho = pi_ref(a|s) / pi_theta(a|s), elementwise (>= 0)."""
    log_rho = logp_ref - logp
    return torch.expm1(log_rho) - log_rho


def exact_kl(logp_all: torch.Tensor, logp_ref_all: torch.Tensor,
             valid: torch.Tensor) -> torch.Tensor:
    """sum_a pi_theta(a|s_t) (log pi_theta(a|s_t) - log pi_ref(a|s_t)) per state, (N, T)."""
    return (logp_all.exp() * (logp_all - logp_ref_all)).sum(-1) * valid


def token_rewards(score: np.ndarray, kl: np.ndarray, n: np.ndarray, beta: float) -> np.ndarray:
    """r_t = -beta k_t + [t = n - 1] r_phi, as a (T, N) array (0 after the episode ends).

    score (N,), kl (N, T) per-token estimates (0 where not valid), n (N,) tokens per completion.
    """
    r = -beta * np.asarray(kl, dtype=np.float64).T.copy()
    r[n - 1, np.arange(len(n))] += score
    r[np.arange(r.shape[0])[:, None] >= n[None]] = 0.0
    return r


def baseline(returns0: np.ndarray, kind: str, k: int) -> np.ndarray:
    """b per completion (N,) from the returns G_0 (N,); completions of one prompt are k in a
    row (index prompt * k + j)."""
    if kind == "none":
        return np.zeros_like(returns0)
    if kind == "mean":
        return np.full_like(returns0, returns0.mean())
    if kind == "rloo":
        g = returns0.reshape(-1, k)
        return ((g.sum(1, keepdims=True) - g) / (k - 1)).reshape(-1)
    raise ValueError(f"baseline must be one of {', '.join(BASELINES)}, got {kind!r}")


@dataclass
class Rollout:
    """One batch of completions: N = prompts_per_step x k; arrays as in ``model``."""

    prompts: torch.Tensor      # (N,)
    completions: torch.Tensor  # (N, T)
    n: torch.Tensor            # (N,) tokens that count
    valid: torch.Tensor        # (N, T)
    logp_ref: torch.Tensor     # (N, T) log pi_ref(a_t|s_t)
    logp_ref_all: torch.Tensor  # (N, T, V)
    proxy: np.ndarray          # (N,) r_phi(x, y), calibrated
    gold: np.ndarray           # (N,)


class Finetuner:
    """pi_theta, started from pi_ref, trained against r_phi - beta KL; ``step()`` per update."""

    def __init__(self, policy: TinyLM, ref: TinyLM, rm: RewardModel, lang: Language,
                 s: RLHFSettings, rng: np.random.Generator, gen: torch.Generator):
        self.policy, self.ref, self.rm, self.lang, self.s = policy, ref, rm, lang, s
        self.rng, self.gen = rng, gen
        # Plain Adam, not algos.base.adam: that one is fused (another kernel, other floats in
        # the last bits, so other RLHF results), and importing algos brings in Gymnasium.
        self.opt = torch.optim.Adam(policy.parameters(), lr=s.lr)
        for m in (ref, rm):
            m.requires_grad_(False)

    def rollout(self, n_prompts: int, temperature: float = 1.0,
                seed: int | None = None) -> Rollout:
        """k completions of each of n_prompts prompts, from the training stream, or (``seed``)
        from a stream of their own, so that measuring does not change the training."""
        lang, k = self.lang, self.s.k
        rng, gen = self.rng, self.gen
        if seed is not None:
            rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
        prompts = torch.as_tensor(rng.integers(0, lang.n_prompts, n_prompts))
        prompts = prompts.repeat_interleave(k)
        ys = self.policy.sample(prompts, lang.max_len, lang.eos, temperature, gen)
        n = lengths(ys.numpy(), lang.eos)
        p, c, nt, valid = as_tensors(prompts.numpy(), ys.numpy(), n)
        with torch.no_grad():
            logp_ref, logp_ref_all = self.ref.log_probs(p, c, valid)
            proxy = self.rm(p, c, nt).numpy().astype(np.float64)
        return Rollout(p, c, nt, valid, logp_ref, logp_ref_all, proxy,
                       gold_score(lang, ys.numpy()))

    def advantages(self, ro: Rollout, logp: torch.Tensor) -> tuple[np.ndarray, np.ndarray,
                                                                    torch.Tensor]:
        """G_t (T, N), b (N,) and the per-token KL estimates used in the reward (N, T)."""
        est = kl_k1 if self.s.kl_estimator == "k1" else kl_k3
        kl = est(logp.detach(), ro.logp_ref) * ro.valid
        r = token_rewards(ro.proxy, kl.numpy(), ro.n.numpy(), self.s.beta)
        G = discounted_cumsum(r, self.s.gamma)
        return G, baseline(G[0], self.s.baseline, self.s.k), kl

    def step(self) -> dict[str, float]:
        s, ro = self.s, self.rollout(self.s.prompts_per_step)
        logp, logp_all = self.policy.log_probs(ro.prompts, ro.completions, ro.valid)
        G, b, kl = self.advantages(ro, logp)
        A = torch.as_tensor((G - b[None]).T.copy(), dtype=torch.float32) * ro.valid
        N = len(ro.prompts)
        with torch.no_grad():
            entropy = -(logp_all.exp() * logp_all).sum(-1)[ro.valid].mean().item()
            kl_exact = exact_kl(logp_all, ro.logp_ref_all, ro.valid).sum(1).mean().item()
            k1 = kl_k1(logp, ro.logp_ref)[ro.valid].sum().item() / N
            k3 = kl_k3(logp, ro.logp_ref)[ro.valid].sum().item() / N
        if s.update == "reinforce":
            losses = [self._apply(-(logp * A).sum() / N)]
        else:
            old = logp.detach()
            losses = []
            for epoch in range(s.ppo_epochs):
                if epoch:
                    logp, _ = self.policy.log_probs(ro.prompts, ro.completions, ro.valid)
                ratio = (logp - old)[ro.valid].exp()
                tokens = ro.valid.sum()
                losses.append(self._apply(clipped_surrogate(ratio, A[ro.valid], s.clip_range)
                                          * tokens / N))
        loss, norm = zip(*losses, strict=True)
        return {"proxy": float(ro.proxy.mean()), "gold": float(ro.gold.mean()),
                "kl": kl_exact, "kl_k1": k1, "kl_k3": k3, "return": float(G[0].mean()),
                "length": float(ro.n.float().mean()), "entropy": entropy,
                "loss": float(np.mean(loss)), "grad_norm": float(np.mean(norm)),
                "kl_in_reward": float(kl.sum().item() / N)}

    def _apply(self, loss: torch.Tensor) -> tuple[float, float]:
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for p in self.policy.parameters() if p.grad is not None]
        max_norm = self.s.max_grad_norm if self.s.max_grad_norm is not None else float("inf")
        norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
        self.opt.step()
        return loss.item(), float(norm)

    @torch.no_grad()
    def evaluate(self, n: int, seed: int, temperature: float = 1.0) -> dict[str, float]:
        """Mean proxy, gold, exact KL and length over ~n completions of pi_theta, drawn
        from ``seed`` (the same prompts and random stream before and after training)."""
        ro = self.rollout(max(n // self.s.k, 1), temperature, seed)
        logp, logp_all = self.policy.log_probs(ro.prompts, ro.completions, ro.valid)
        kl = exact_kl(logp_all, ro.logp_ref_all, ro.valid).sum(1)
        return {"proxy": float(ro.proxy.mean()), "gold": float(ro.gold.mean()),
                "kl": float(kl.mean()), "length": float(ro.n.float().mean())}

    def gradient_variance(self, n: int, seed: int) -> dict[str, dict[str, float]]:
        """Per-completion gradients g_i = grad sum_t log pi_theta(a_t|s_t) (G_t - b_i) of
        each baseline, at the current pi_theta on ~n completions, through
        ``rlfoundations.stats.gradient_stats`` (mean norm, total and relative variance,
        mean cosine with the others' mean), as ``rlf experiment gradient-variance`` on CartPole.
        One backward pass per completion for sum_t log pi G_t and one for sum_t log pi; each
        baseline's g_i is their combination g_G - b_i g_1."""
        ro = self.rollout(max(n // self.s.k, 2), seed=seed)
        params = [p for p in self.policy.parameters()]
        logp, _ = self.policy.log_probs(ro.prompts, ro.completions, ro.valid)
        G, _, _ = self.advantages(ro, logp)
        Gt = torch.as_tensor(G.T.copy(), dtype=torch.float32)
        rows: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])
        for i in range(len(ro.prompts)):
            for out, w in ((rows[0], Gt[i]), (rows[1], None)):
                obj = (logp[i] * w).sum() if w is not None else logp[i].sum()
                grads = torch.autograd.grad(obj, params, retain_graph=True, allow_unused=True)
                out.append(torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                                      for g, p in zip(grads, params, strict=True)]).numpy())
        gG, g1 = np.stack(rows[0]), np.stack(rows[1])
        return {kind: gradient_stats(gG - baseline(G[0], kind, self.s.k)[:, None] * g1)
                for kind in BASELINES}
