"""A lean ``step`` for three of Gymnasium's MuJoCo robots: Hopper-v5, Walker2d-v5, HalfCheetah-v5.

Why by hand: around each physics step Gymnasium's own ``step`` spends about as much time in
small numpy calls as MuJoCo spends simulating. Hopper-v5, measured on this project's 2-core
machine: 217 us a step, of which ``mj_step`` (4 frames) is 114 us; ``is_healthy`` runs
twice (each time concatenating the state vector and reducing it), ``np.clip`` goes through
its Python wrapper, positions are flattened into copies. No maintained package steps the v5
robots any faster on a CPU (envpool ships its own v4-era MuJoCo envs, a different MDP).

What stays the same: these classes *are* Gymnasium's envs (subclasses, built by
``gym.make`` from the same spec, so the same model, reset, wrappers and time limit). Only
``step`` is overridden, and it makes the same MuJoCo calls (``do_simulation``: ctrl,
``mj_step`` for ``frame_skip`` frames, ``mj_rnePostConstraint``) and the same float
operations in the same order. Observation, reward, termination and info are therefore
equal to Gymnasium's bit for bit: ``tests/test_lean_envs.py`` steps both side by side on
random actions, with default and non-default settings, and compares every field exactly.

The overridden ``step`` reads the settings that Gymnasium's ``__init__`` stores in private
attributes (``_healthy_z_range``, ...). Should a Gymnasium release rename one, ``lean`` is
False and ``step`` is the parent's own (tested).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

_COMMON = ("_forward_reward_weight", "_ctrl_cost_weight",
           "_exclude_current_positions_from_observation")
_UPRIGHT = (*_COMMON, "_healthy_reward", "_terminate_when_unhealthy", "_healthy_z_range",
            "_healthy_angle_range")


class _Lean(MujocoEnv):
    """``lean``: whether the parent env has every setting this step reads."""

    SETTINGS: tuple[str, ...] = ()
    lean = False
    # The parent's settings this step reads (declared, not defined: ``hasattr`` checks them).
    _forward_reward_weight: float
    _ctrl_cost_weight: float
    _exclude_current_positions_from_observation: bool
    _healthy_reward: float
    _terminate_when_unhealthy: bool
    _healthy_z_range: tuple[float, float]
    _healthy_angle_range: tuple[float, float]
    _healthy_state_range: tuple[float, float]

    def _check_lean(self) -> None:
        self.lean = all(hasattr(self, name) for name in self.SETTINGS)

    def _forward(self, action):
        """do_simulation and x_velocity = (x_after - x_before) / dt, as the parent."""
        x_before = self.data.qpos[0]
        self.do_simulation(action, self.frame_skip)
        x_after = self.data.qpos[0]
        return x_after, (x_after - x_before) / self.dt

    def _positions(self, obs: np.ndarray) -> int:
        """Write qpos (without x where excluded) into ``obs``; how many were written."""
        qpos = self.data.qpos
        skip = 1 if self._exclude_current_positions_from_observation else 0
        obs[: qpos.size - skip] = qpos[skip:]
        return qpos.size - skip


class _LeanUpright(_Lean):
    """Hopper and Walker2d: a reward for staying healthy, termination when not, velocities
    clipped to +-10 in the observation."""

    SETTINGS: tuple[str, ...] = _UPRIGHT

    def _healthy(self) -> bool:
        """The parent's ``is_healthy``: z and the torso angle inside their ranges."""
        z, angle = self.data.qpos[1], self.data.qpos[2]
        min_z, max_z = self._healthy_z_range
        min_angle, max_angle = self._healthy_angle_range
        return bool(min_z < z < max_z and min_angle < angle < max_angle)

    def step(self, action):
        if not self.lean:
            return super().step(action)
        x_after, x_velocity = self._forward(action)
        qvel = self.data.qvel
        obs = np.empty(self.observation_space.shape[0])
        k = self._positions(obs)
        # np.clip(qvel, -10, 10) without its Python wrapper: the same floats (NaN included).
        np.minimum(np.maximum(qvel, -10.0), 10.0, out=obs[k:])
        healthy = self._healthy()
        forward_reward = self._forward_reward_weight * x_velocity
        healthy_reward = healthy * self._healthy_reward
        ctrl_cost = self._ctrl_cost_weight * np.square(action).sum()
        reward = forward_reward + healthy_reward - ctrl_cost
        info = {"x_position": x_after,
                "z_distance_from_origin": self.data.qpos[1] - self.init_qpos[1],
                "x_velocity": x_velocity, "reward_forward": forward_reward,
                "reward_ctrl": -ctrl_cost, "reward_survive": healthy_reward}
        if self.render_mode == "human":
            self.render()
        terminated = (not healthy) and self._terminate_when_unhealthy
        return obs, reward, terminated, False, info


class LeanHopper(_LeanUpright, HopperEnv):
    """Hopper-v5 (``HopperEnv``) with the lean step."""

    SETTINGS = (*_UPRIGHT, "_healthy_state_range")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._check_lean()

    def _healthy(self) -> bool:
        """Hopper's ``is_healthy`` adds: every state entry after the first two (qpos[2:],
        qvel) strictly inside ``healthy_state_range``. Compared as Python floats (1.4 us
        here, against 6 us for four array reductions): the same answer, NaN included."""
        if not super()._healthy():
            return False
        lo, hi = self._healthy_state_range
        return all(lo < x < hi for x in self.data.qpos[2:].tolist() + self.data.qvel.tolist())


class LeanWalker2d(_LeanUpright, Walker2dEnv):
    """Walker2d-v5 (``Walker2dEnv``) with the lean step."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._check_lean()


class LeanHalfCheetah(_Lean, HalfCheetahEnv):
    """HalfCheetah-v5 (``HalfCheetahEnv``) with the lean step: never terminates, velocities
    unclipped."""

    SETTINGS = _COMMON

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._check_lean()

    def step(self, action):
        if not self.lean:
            return super().step(action)
        x_after, x_velocity = self._forward(action)
        obs = np.empty(self.observation_space.shape[0])
        obs[self._positions(obs):] = self.data.qvel
        forward_reward = self._forward_reward_weight * x_velocity
        ctrl_cost = self._ctrl_cost_weight * np.square(action).sum()
        reward = forward_reward - ctrl_cost
        info = {"x_position": x_after, "x_velocity": x_velocity,
                "reward_forward": forward_reward, "reward_ctrl": -ctrl_cost}
        if self.render_mode == "human":
            self.render()
        return obs, reward, False, False, info


LEAN = {"Hopper-v5": (HopperEnv, LeanHopper), "Walker2d-v5": (Walker2dEnv, LeanWalker2d),
        "HalfCheetah-v5": (HalfCheetahEnv, LeanHalfCheetah)}
"""Env id -> (Gymnasium's class its spec names, the lean subclass)."""


def lean_spec(spec):
    """``spec`` with the lean class as its entry point, for ``gym.make``; None when the env
    has none, or when the spec no longer names the Gymnasium class it was written for."""
    parent, lean = LEAN.get(spec.id, (None, None))
    if parent is None or spec.entry_point != f"{parent.__module__}:{parent.__name__}":
        return None
    return dataclasses.replace(spec, entry_point=lean)
