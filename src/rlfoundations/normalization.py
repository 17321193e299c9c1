"""Running normalization of observations and rewards (the RL Zoo's ``normalize: true``).

numpy only (no torch): the statistics live beside the envs, and a checkpoint stores them as a
dict of numpy arrays (``state_dict``), which safetensors writes as it is.

* ``RunningMeanStd``: mean, variance and count of every sample seen, merged batch by batch.
* ``ObservationNormalizer``: s -> clip((s - mu) / sqrt(sigma^2 + eps), -c, c), per dimension.
* ``RewardScaler``: r_t -> clip(r_t / sqrt(Var[G] + eps), -c, c), where G is each env's running
  discounted return; only what learning sees changes, logged returns stay raw.

The semantics are Stable-Baselines3's ``VecNormalize`` (defaults clip 10, eps 1e-8, a prior
count of 1e-4 with mean 0 and variance 1), so a run with ``normalize_obs`` and
``normalize_reward`` sees the same numbers as the Zoo's runs it is compared with.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["ObservationNormalizer", "RewardScaler", "RunningMeanStd"]


def _as_shape(shape: int | Sequence[int]) -> tuple[int, ...]:
    if isinstance(shape, int | np.integer):
        return (int(shape),)
    return tuple(int(s) for s in shape)


class RunningMeanStd:
    """Mean, variance (population, ddof 0) and count of all samples seen, per element.

    A batch x_1..x_n of shape (n, *shape) with mean m_B, variance v_B is merged into the
    running (m_A, v_A, n_A) by the parallel formula of Chan, Golub and LeVeque (1979):

        delta = m_B - m_A,   n = n_A + n_B
        m     = m_A + delta n_B / n
        M2    = v_A n_A + v_B n_B + delta^2 n_A n_B / n
        v     = M2 / n

    which equals the mean and variance of the concatenated data (exactly, up to rounding)
    whatever the batch sizes. The running state starts at mean 0, variance 1 and count
    ``epsilon`` (Stable-Baselines3's prior: 1e-4, so normalizing before any update is the
    identity, and the first batch all but replaces the prior); ``epsilon=0`` gives the exact
    statistics of the data alone. Statistics are float64 whatever the input dtype.
    """

    def __init__(self, shape: int | Sequence[int] = (), epsilon: float = 1e-4):
        if epsilon < 0:
            raise ValueError(f"epsilon (the prior count) must be >= 0, got {epsilon}")
        self.shape = _as_shape(shape)
        self.mean = np.zeros(self.shape, np.float64)
        self.var = np.ones(self.shape, np.float64)
        self.count = float(epsilon)

    def update(self, x: np.ndarray) -> None:
        """Merge a batch ``x`` of shape (n, *shape) (n >= 1) into the statistics."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[1:] != self.shape or x.shape[0] == 0:
            raise ValueError(f"expected a batch of shape (n >= 1, *{self.shape}), got {x.shape}")
        self.update_from_moments(x.mean(axis=0), x.var(axis=0), x.shape[0])

    def update_from_moments(self, batch_mean: np.ndarray, batch_var: np.ndarray | float,
                            batch_count: float) -> None:
        """Chan et al.'s merge of a batch given by its mean, variance and count."""
        total = self.count + batch_count
        delta = batch_mean - self.mean
        m2 = (self.var * self.count + batch_var * batch_count
              + np.square(delta) * (self.count * batch_count / total))
        # np.asarray: 0-d arithmetic gives numpy scalars, which safetensors cannot write
        self.mean = np.asarray(self.mean + delta * (batch_count / total), np.float64)
        self.var = np.asarray(m2 / total, np.float64)
        self.count = float(total)

    def state_dict(self) -> dict[str, np.ndarray]:
        """{"mean", "var", "count"} as float64 arrays (mean, var: ``shape``; count: (1,))."""
        return {"mean": np.array(self.mean, np.float64), "var": np.array(self.var, np.float64),
                "count": np.array([self.count], np.float64)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        mean, var = np.asarray(state["mean"], np.float64), np.asarray(state["var"], np.float64)
        if mean.shape != self.shape or var.shape != self.shape:
            raise ValueError(f"state has mean {mean.shape} / var {var.shape}, expected "
                             f"{self.shape}")
        self.mean, self.var = mean.copy(), var.copy()
        self.count = float(np.asarray(state["count"]).reshape(-1)[0])


class _Switch:
    """``training`` (statistics move) or frozen (``eval()``: evaluation must not move them),
    the names torch modules use."""

    training: bool = True

    @property
    def frozen(self) -> bool:
        return not self.training

    def train(self, mode: bool = True):
        self.training = bool(mode)
        return self

    def eval(self):
        return self.train(False)


class ObservationNormalizer(_Switch):
    """s -> clip((s - mu) / sqrt(sigma^2 + eps), -clip, clip), mu and sigma^2 running per dim.

    ``normalizer(obs)`` updates the statistics with the batch (while ``training``) and then
    normalizes it with the updated statistics, as VecNormalize does on every step;
    ``normalize(obs)`` only transforms. ``eval()`` freezes the statistics (evaluation must
    not move them), ``train()`` unfreezes them; ``frozen`` is ``not training``.

    Shapes: obs (..., obs_dim) -> (..., obs_dim) in ``dtype`` (float32: what the networks
    take). MuJoCo gives float64 observations; the statistics stay float64.
    """

    def __init__(self, obs_dim: int | Sequence[int], clip: float = 10.0, eps: float = 1e-8,
                 epsilon: float = 1e-4, dtype=np.float32):
        if clip <= 0 or eps < 0:
            raise ValueError(f"clip must be > 0 and eps >= 0, got clip={clip}, eps={eps}")
        self.rms = RunningMeanStd(obs_dim, epsilon)
        self.clip, self.eps, self.dtype = float(clip), float(eps), dtype
        self.training = True

    def _flat(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape[-len(self.rms.shape):] != self.rms.shape:
            raise ValueError(f"observations of shape {obs.shape} do not end in the normalizer's "
                             f"shape {self.rms.shape}")
        return obs.reshape(-1, *self.rms.shape)

    def update(self, obs: np.ndarray) -> None:
        """Merge obs (..., obs_dim) into the statistics (explicitly: ignores ``training``)."""
        self.rms.update(self._flat(obs))

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """(obs - mu) / sqrt(sigma^2 + eps), clipped to +-clip; the statistics do not move."""
        obs = np.asarray(obs)
        if obs.shape[-len(self.rms.shape):] != self.rms.shape:
            self._flat(obs)  # raises with the message
        z = obs - self.rms.mean
        z /= np.sqrt(self.rms.var + self.eps)
        # np.minimum/np.maximum: np.clip's dispatch cost several times more on a (1, 17) row
        np.minimum(z, self.clip, out=z)
        np.maximum(z, -self.clip, out=z)
        return z.astype(self.dtype, copy=False)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.training:
            self.update(obs)
        return self.normalize(obs)

    def state_dict(self) -> dict[str, np.ndarray]:
        return self.rms.state_dict()

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.rms.load_state_dict(state)


class RewardScaler(_Switch):
    """r_t -> clip(r_t / sqrt(Var[G] + eps), -clip, clip) for learning; no mean is subtracted.

    Each env i keeps a running discounted return, reset where its episode ended:

        G_i <- gamma G_i + r_i          (then G_i <- 0 where terminated or truncated)

    and the variance Var[G] is a ``RunningMeanStd`` over every G_i seen (one scalar for all
    envs). These are Stable-Baselines3 ``VecNormalize``'s semantics (its ``returns``,
    ``ret_rms``): the update comes before scaling, so r_t is scaled by the variance that
    includes G_t. Gymnasium's NormalizeReward differs slightly (it resets G on termination
    only, before adding r_t). Logged episode returns must stay raw: the scaler returns new
    arrays and never touches its inputs.

    Gymnasium's NEXT_STEP autoreset adds a step after each episode end that belongs to no
    episode (reward 0); pass ``valid`` (False there) so such steps neither move G nor the
    statistics (their reward is passed through scaled, i.e. 0). SB3 has no such step.

    Shapes: rewards, dones, valid (N,) for ``num_envs`` N; ``scale_rollout`` takes (T, N).
    """

    def __init__(self, num_envs: int, gamma: float, clip: float = 10.0, eps: float = 1e-8,
                 epsilon: float = 1e-4):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if clip <= 0 or eps < 0:
            raise ValueError(f"clip must be > 0 and eps >= 0, got clip={clip}, eps={eps}")
        self.num_envs, self.gamma = int(num_envs), float(gamma)
        self.clip, self.eps = float(clip), float(eps)
        self.rms = RunningMeanStd((), epsilon)
        self.returns = np.zeros(self.num_envs, np.float64)
        self.training = True

    def scale(self, rewards: np.ndarray) -> np.ndarray:
        """r / sqrt(Var[G] + eps), clipped to +-clip; nothing is updated."""
        r = np.asarray(rewards, np.float64) / np.sqrt(self.rms.var + self.eps)
        np.minimum(r, self.clip, out=r)
        return np.maximum(r, -self.clip, out=r)

    def __call__(self, rewards: np.ndarray, dones: np.ndarray,
                 valid: np.ndarray | None = None) -> np.ndarray:
        """One vector-env step: update G and Var[G] (while ``training``), return the scaled
        rewards (N,) float64, then reset G where ``dones`` (terminated | truncated)."""
        rewards = np.asarray(rewards, np.float64)
        dones = np.asarray(dones, bool)
        if rewards.shape != (self.num_envs,) or dones.shape != (self.num_envs,):
            raise ValueError(f"rewards and dones must have shape ({self.num_envs},), got "
                             f"{rewards.shape} and {dones.shape}")
        if self.training:
            if valid is None:
                self.returns = self.returns * self.gamma + rewards
                self.rms.update(self.returns)
            else:
                valid = np.asarray(valid, bool)
                self.returns = np.where(valid, self.returns * self.gamma + rewards, self.returns)
                if valid.any():
                    self.rms.update(self.returns[valid])
        out = self.scale(rewards)
        self.returns[dones] = 0.0
        return out

    def scale_rollout(self, rewards: np.ndarray, dones: np.ndarray,
                      valid: np.ndarray | None = None) -> np.ndarray:
        """The same, step by step over a rollout (T, N) -> (T, N): the scaler called at every
        step as the envs produced them (a loop over T, never over envs)."""
        rewards = np.asarray(rewards)
        out = np.empty(rewards.shape, np.float64)
        for t in range(rewards.shape[0]):
            out[t] = self(rewards[t], dones[t], None if valid is None else valid[t])
        return out

    def state_dict(self) -> dict[str, np.ndarray]:
        """The return statistics and each env's running return G, (N,)."""
        return self.rms.state_dict() | {"returns": self.returns.copy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        returns = np.asarray(state["returns"], np.float64)
        if returns.shape != (self.num_envs,):
            raise ValueError(f"state has returns of shape {returns.shape}, expected "
                             f"({self.num_envs},)")
        self.rms.load_state_dict(state)
        self.returns = returns.copy()
