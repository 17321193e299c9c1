"""A numpy-batched Pendulum-v1: N pendulums stepped together, without a Python loop over envs.

Why this is hand-written: Gymnasium ships a native vector env for CartPole-v1
(``CartPoleVectorEnv``, about 1M random steps/s at 64 envs) but none for Pendulum-v1, whose only
batched form is ``SyncVectorEnv``, a Python loop over single envs (about 35k to 58k steps/s).
``PendulumVectorEnv`` is modelled on ``gymnasium.envs.classic_control.cartpole.CartPoleVectorEnv``
and reproduces ``gym.make("Pendulum-v1")`` (which adds ``TimeLimit(max_episode_steps=200)``)
driven by ``SyncVectorEnv`` step for step.

Dynamics (``gymnasium.envs.classic_control.pendulum.PendulumEnv.step``, in its order), with
g = 10, m = l = 1, dt = 0.05, max_torque = 2, max_speed = 8::

    u      = clip(a, -max_torque, max_torque)
    r      = -(angle_normalize(th)^2 + 0.1 thdot^2 + 0.001 u^2)     reward of (th, thdot, u)
    thdot' = clip(thdot + (3 g / (2 l) sin(th) + 3 / (m l^2) u) dt, -max_speed, max_speed)
    th'    = th + thdot' dt                                           the new thdot, not the old
    obs    = (cos th', sin th', thdot')                               float32
    angle_normalize(x) = ((x + pi) mod 2 pi) - pi

The state (th, thdot) is float64, as in Gymnasium; u keeps the dtype of the action (float32 for
actions from the action space), and the Python-float constants combine with it as in Gymnasium's
scalar code, so ``0.001 u^2`` and ``3 / (m l^2) u`` are computed in float32 there as here.
Start state: th ~ U(-pi, pi), thdot ~ U(-1, 1). Episodes end only by truncation after
``max_episode_steps`` (200) steps; ``terminated`` is always False.

Equality with Gymnasium (tests/test_pendulum_vec.py compares the two step for step):

- state, observations, truncations: bit-identical on the machines measured, reset states
  included (see RNG below); the tests allow 1e-12 (state) and 1e-6 (float32 obs) in case a CPU's
  vectorized sin/cos loop rounds differently from its one-element call.
- rewards: Gymnasium squares numpy *scalars* (``x**2`` on ``np.float64`` / ``np.float32``), which
  numpy sends through libm ``pow``; ``pow(x, 2)`` is off from the correctly rounded ``x * x`` by one
  ulp for about 0.1% of inputs, and numpy has no vectorized libm ``pow`` (array ``x**2`` is
  ``x * x``). So a reward can differ from Gymnasium's by about 1e-15 relative (float64 terms) or
  5e-10 absolute (the float32 torque term). Rewards never feed back into the dynamics.

RNG: each env i owns a ``numpy.random.Generator`` made by ``gymnasium.utils.seeding.np_random``,
used only for resets (once per episode); ``reset(seed=s)`` seeds env i with ``s + i``, as
``SyncVectorEnv`` does, and a reset draws the same two doubles that ``PendulumEnv.reset``'s
``np_random.uniform(low, high)`` draws. So env i's start states equal those of
``gym.make("Pendulum-v1").reset(seed=s + i)`` and of its later autoresets.

Autoreset: ``AutoresetMode.NEXT_STEP``, as ``CartPoleVectorEnv`` and ``SyncVectorEnv``: the step
after env i's episode is truncated, env i is reset; that step returns its reset observation,
reward 0, terminated False, truncated False, and ignores its action. Autoresets use the default
start bounds, like ``SyncVectorEnv``'s ``env.reset()``; ``reset(options=...)`` bounds apply to
that reset only.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from gymnasium.envs.classic_control import utils
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

__all__ = ["PendulumVectorEnv", "angle_normalize"]

DEFAULT_X = np.pi
DEFAULT_Y = 1.0


def angle_normalize(x: np.ndarray) -> np.ndarray:
    """Wrap angles into [-pi, pi): ``((x + pi) mod 2 pi) - pi``, as Gymnasium's. Shape (N,)."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


class PendulumVectorEnv(VectorEnv[npt.NDArray[np.float32], npt.NDArray[np.float32], np.ndarray]):
    """N independent Pendulum-v1 envs stepped as arrays.

    Args:
        num_envs: N, the number of pendulums.
        max_episode_steps: steps after which an episode is truncated (Pendulum-v1: 200).
        render_mode: must be None; this env does not render.
        g: gravity (Pendulum-v1's default 10.0).

    Shapes:
        actions        (N, 1)  torque, any float dtype; clipped to [-2, 2] inside ``step``
        observations   (N, 3)  float32 (cos th, sin th, thdot)
        rewards        (N,)    float64, as ``SyncVectorEnv`` returns them
        terminated     (N,)    bool, always False
        truncated      (N,)    bool
        state          (N, 2)  float64 (th, thdot), a copy; row i matches env i's
                               ``env.unwrapped.state`` of a Gymnasium Pendulum-v1
    """

    metadata = {
        "render_modes": [],
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }
    max_episode_steps: int
    max_speed: int
    max_torque: float
    dt: float
    _gravity_coef: float
    _torque_coef: float
    steps: np.ndarray
    _autoreset: np.ndarray
    _default_high: np.ndarray

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = 200,
        render_mode: str | None = None,
        g: float = 10.0,
    ) -> None:
        if not isinstance(num_envs, numbers.Integral) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not isinstance(max_episode_steps, numbers.Integral) or max_episode_steps < 1:
            raise ValueError(
                f"max_episode_steps must be a positive integer, got {max_episode_steps!r}"
            )
        if render_mode is not None:
            raise ValueError(
                f"PendulumVectorEnv does not render: render_mode must be None, got {render_mode!r}"
                ' (for frames use gym.make("Pendulum-v1", render_mode="rgb_array"))'
            )
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode

        # Python scalars on purpose, as in PendulumEnv: numpy treats them as "weak", so a float32
        # action stays float32 in `0.001 * u**2` and `3 / (m l^2) * u`, exactly as Gymnasium does.
        self.max_speed = 8
        self.max_torque = 2.0
        self.dt = 0.05
        self.g = float(g)
        self.m = 1.0
        self.l = 1.0
        # Gymnasium evaluates `3 * g / (2 * l) * np.sin(th) + 3.0 / (m * l**2) * u` left to right;
        # the constant factors are folded here in the same order, so the products are unchanged.
        self._gravity_coef = 3 * self.g / (2 * self.l)
        self._torque_coef = 3.0 / (self.m * self.l**2)

        high = np.array([1.0, 1.0, self.max_speed], dtype=np.float32)
        self.single_action_space = spaces.Box(
            low=-self.max_torque, high=self.max_torque, shape=(1,), dtype=np.float32
        )
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = spaces.Box(low=-high, high=high, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

        self.th: np.ndarray | None = None  # (N,) float64
        self.thdot: np.ndarray | None = None  # (N,) float64
        self._sin_th: np.ndarray | None = None  # (N,) sin(th), from the last observation
        self.steps = np.zeros(self.num_envs, dtype=np.int64)  # (N,) steps in the episode
        self._autoreset = np.zeros(self.num_envs, dtype=np.bool_)  # (N,) reset on next step
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._default_high = np.array([DEFAULT_X, DEFAULT_Y])

    def rng_states(self) -> list[Any]:
        """Each env's numpy Generator state (JSON-able; None before its first reset)."""
        return [None if g is None else g.bit_generator.state for g in self._rngs]

    def set_rng_states(self, states: list[Any]) -> None:
        for i, state in enumerate(states):
            if state is not None:
                if self._rngs[i] is None:
                    self._rngs[i], _ = seeding.np_random(0)
                rng = self._rngs[i]
                assert rng is not None
                rng.bit_generator.state = state

    @property
    def state(self) -> np.ndarray:
        """(N, 2) float64 copy of (th, thdot) per env."""
        if self.th is None:
            raise ResetNeeded("PendulumVectorEnv has no state before reset() is called")
        assert self.thdot is not None
        return np.stack((self.th, self.thdot), axis=1)

    def _draw_start_states(
        self, env_ids: np.ndarray, high: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Start states for the envs ``env_ids`` (K,), from each env's own Generator.

        ``Generator.uniform(low, high)`` with (2,) bounds is ``low + (high - low) * U`` with U two
        doubles from ``next_double``; ``Generator.random(2)`` draws the same two doubles at a
        fifteenth of the call overhead, and the affine map is applied to all K envs at once.
        Returns th, thdot, each (K,) float64.
        """
        draws = np.empty((len(env_ids), 2))
        rngs = self._rngs
        for k, i in enumerate(env_ids.tolist()):  # only the envs that reset: rare
            draws[k] = rngs[i].random(2)
        low = -high
        start = low + (high - low) * draws
        return start[:, 0], start[:, 1]

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """Reset all envs. Returns observations (N, 3) float32 and an empty info dict.

        Args:
            seed: None (keep each env's Generator; seed fresh ones from entropy), an int s (env i
                gets seed s + i, as in ``SyncVectorEnv``) or a list of N ints or Nones.
            options: ``{"x_init": float, "y_init": float}`` start bounds for this reset, as
                ``PendulumEnv.reset``'s (defaults pi and 1.0).
        """
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seed = int(seed)
            super().reset(seed=seed)
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = [None if s is None else int(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(
                    f"seed as a list must have num_envs={self.num_envs} entries, got {len(seeds)}"
                )
        for i, s in enumerate(seeds):
            if s is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(s)

        if options is None:
            high = self._default_high
        else:
            x = utils.verify_number_and_cast(options.get("x_init", DEFAULT_X))
            y = utils.verify_number_and_cast(options.get("y_init", DEFAULT_Y))
            high = np.array([x, y])

        self.th, self.thdot = self._draw_start_states(np.arange(self.num_envs), high)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self._autoreset = np.zeros(self.num_envs, dtype=np.bool_)
        return self._observations(), {}

    def step(
        self, actions: npt.ArrayLike
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float64],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        dict[str, Any],
    ]:
        """Advance every env one step (see the module docstring for the equations).

        Args:
            actions: (N, 1) torques. Values outside [-2, 2] are clipped, as in Gymnasium.

        Returns:
            observations (N, 3) float32, rewards (N,) float64, terminated (N,) bool,
            truncated (N,) bool, info {}.
        """
        if self.th is None:
            raise ResetNeeded("Cannot call PendulumVectorEnv.step() before reset()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, 1):
            raise ValueError(
                f"actions must have shape (num_envs, 1) = ({self.num_envs}, 1), "
                f"got {actions.shape}"
            )
        th, thdot, sin_th = self.th, self.thdot, self._sin_th
        assert thdot is not None and sin_th is not None  # set with th by reset()
        u = np.clip(actions[:, 0], -self.max_torque, self.max_torque)

        costs = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * (u**2)
        # sin(th) was computed for the last observation; same array, same ufunc, same bits.
        newthdot = thdot + (self._gravity_coef * sin_th + self._torque_coef * u) * self.dt
        newthdot = np.clip(newthdot, -self.max_speed, self.max_speed)
        newth = th + newthdot * self.dt
        rewards = -costs

        self.steps += 1
        truncated = self.steps >= self.max_episode_steps

        # NEXT_STEP autoreset: envs whose episode ended on the previous step start a new one now;
        # the step computed above for them is discarded (their action is ignored).
        if self._autoreset.any():
            env_ids = np.flatnonzero(self._autoreset)
            newth[env_ids], newthdot[env_ids] = self._draw_start_states(
                env_ids, self._default_high
            )
            self.steps[env_ids] = 0
            rewards[env_ids] = 0.0
            truncated[env_ids] = False

        self.th, self.thdot = newth, newthdot
        self._autoreset = truncated  # terminated is always False
        terminated = np.zeros(self.num_envs, dtype=np.bool_)
        return self._observations(), rewards, terminated, truncated.copy(), {}

    def _observations(self) -> npt.NDArray[np.float32]:
        """(N, 3) float32: (cos th, sin th, thdot), each computed in float64 then cast."""
        assert self.th is not None and self.thdot is not None
        self._sin_th = np.sin(self.th)
        obs = np.empty((self.num_envs, 3), dtype=np.float32)
        obs[:, 0] = np.cos(self.th)
        obs[:, 1] = self._sin_th
        obs[:, 2] = self.thdot
        return obs

    def render(self) -> None:
        raise NotImplementedError(
            "PendulumVectorEnv does not render; "
            'use gym.make("Pendulum-v1", render_mode="rgb_array") for frames'
        )
