"""A lean ``step`` for two of Gymnasium's MuJoCo robots: Hopper-v5 and Walker2d-v5.

Why by hand: around each physics step Gymnasium's own ``step`` spends almost as much time in
small numpy calls as MuJoCo spends simulating (benchmarks/lean_envs.py times the two steps,
docs/benchmarks.md has the figures): ``is_healthy`` runs twice (each time concatenating the
state vector and reducing it), ``np.clip`` goes through its Python wrapper, positions are
flattened into copies. HalfCheetah-v5's own step has no health check and nothing comparable
to win (a lean version measured the same, so there is none). No maintained package steps
the v5 robots faster on a CPU (envpool ships its own v4-era MuJoCo envs, a different MDP).
``make_env`` picks the lean class (``lean_spec``) unless told not to or ``RLF_REFERENCE``
is set (``rlfoundations.reference``); Gymnasium's class is then the reference.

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
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

_SETTINGS = ("_forward_reward_weight", "_ctrl_cost_weight",
             "_exclude_current_positions_from_observation", "_healthy_reward",
             "_terminate_when_unhealthy", "_healthy_z_range", "_healthy_angle_range")


class _LeanUpright(MujocoEnv):
    """Hopper and Walker2d: a reward for staying healthy, termination when not, velocities
    clipped to +-10 in the observation. ``lean``: whether the parent env has every setting
    (``SETTINGS``) this step reads."""

    SETTINGS: tuple[str, ...] = _SETTINGS
    lean = False
    # The parent's settings this step reads (declared, not defined: ``hasattr`` checks them).
    _forward_reward_weight: float
    _ctrl_cost_weight: float
    _exclude_current_positions_from_observation: bool
    _healthy_reward: float
    _terminate_when_unhealthy: bool
    _healthy_z_range: tuple[float, float]
    _healthy_angle_range: tuple[float, float]

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.lean = all(hasattr(self, name) for name in self.SETTINGS)

    def _healthy(self) -> bool:
        """The parent's ``is_healthy``: z and the torso angle inside their ranges."""
        z, angle = self.data.qpos[1], self.data.qpos[2]
        min_z, max_z = self._healthy_z_range
        min_angle, max_angle = self._healthy_angle_range
        return bool(min_z < z < max_z and min_angle < angle < max_angle)

    def step(self, action):
        if not self.lean:
            return super().step(action)
        qpos, qvel = self.data.qpos, self.data.qvel
        x_before = qpos[0]
        self.do_simulation(action, self.frame_skip)
        x_after = qpos[0]
        x_velocity = (x_after - x_before) / self.dt
        obs = np.empty(self.observation_space.shape[0])
        skip = 1 if self._exclude_current_positions_from_observation else 0
        k = qpos.size - skip
        obs[:k] = qpos[skip:]
        # np.clip(qvel, -10, 10) without its Python wrapper: the same floats (NaN included).
        np.minimum(np.maximum(qvel, -10.0), 10.0, out=obs[k:])
        healthy = self._healthy()
        forward_reward = self._forward_reward_weight * x_velocity
        healthy_reward = healthy * self._healthy_reward
        ctrl_cost = self._ctrl_cost_weight * np.square(action).sum()
        reward = forward_reward + healthy_reward - ctrl_cost
        info = {"x_position": x_after, "z_distance_from_origin": qpos[1] - self.init_qpos[1],
                "x_velocity": x_velocity, "reward_forward": forward_reward,
                "reward_ctrl": -ctrl_cost, "reward_survive": healthy_reward}
        if self.render_mode == "human":
            self.render()
        terminated = (not healthy) and self._terminate_when_unhealthy
        return obs, reward, terminated, False, info


class LeanHopper(_LeanUpright, HopperEnv):
    """Hopper-v5 (``HopperEnv``) with the lean step."""

    SETTINGS = (*_SETTINGS, "_healthy_state_range")
    _healthy_state_range: tuple[float, float]

    def _healthy(self) -> bool:
        """Hopper's ``is_healthy`` adds: every state entry after the first two (qpos[2:],
        qvel) strictly inside ``healthy_state_range``. Compared as Python floats (cheaper
        than four array reductions on so few entries): the same answer, NaN included."""
        if not super()._healthy():
            return False
        lo, hi = self._healthy_state_range
        return all(lo < x < hi for x in self.data.qpos[2:].tolist() + self.data.qvel.tolist())


class LeanWalker2d(_LeanUpright, Walker2dEnv):
    """Walker2d-v5 (``Walker2dEnv``) with the lean step."""


LEAN = {"Hopper-v5": (HopperEnv, LeanHopper), "Walker2d-v5": (Walker2dEnv, LeanWalker2d)}
"""Env id -> (Gymnasium's class its spec names, the lean subclass)."""


def lean_spec(spec):
    """``spec`` with the lean class as its entry point, for ``gym.make``; None when the env
    has none, or when the spec no longer names the Gymnasium class it was written for."""
    parent, lean = LEAN.get(spec.id, (None, None))
    if parent is None or spec.entry_point != f"{parent.__module__}:{parent.__name__}":
        return None
    return dataclasses.replace(spec, entry_point=lean)
