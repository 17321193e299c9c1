"""Batched environments: ``make_env(env_id, num_envs)``.

Which implementation runs, fastest first (random actions: benchmarks/env_throughput.py,
figures in docs/benchmarks.md):

* a native numpy batch where one exists: Gymnasium's ``CartPoleVectorEnv`` (registered as
  CartPole-v1's ``vector_entry_point``), and this package's ``PendulumVectorEnv``;
* ``SerialVectorEnv`` (a lean loop over ``gym.make`` envs) otherwise, and for fewer than
  ``NATIVE_MIN_ENVS`` envs: a native batch pays a fixed numpy overhead per step call,
  several times one CartPole step.

MuJoCo robots (Hopper-v5, HalfCheetah-v5, ...; ``pip install 'rlfoundations[mujoco]'``) have
no native batch and take SerialVectorEnv (Hopper and Walker2d with the lean step of
``rlfoundations.envs.lean``): at 1 to 8 envs it matched stepping the envs directly and beat
SyncVectorEnv, and AsyncVectorEnv was several times slower on a shared 2-core machine
(benchmarks/mujoco_envs.py, docs/benchmarks.md). Rendering them headless needs
``prepare_rendering`` (MUJOCO_GL=egl).

Every one of them follows Gymnasium 1.x's NEXT_STEP autoreset: the step after an episode
ends returns the reset observation with reward 0 and belongs to no episode; the rollout
marks such steps invalid (``rlfoundations.rollout``).
"""

from __future__ import annotations

import os
import sys

import gymnasium as gym
from gymnasium.vector import AutoresetMode, VectorEnv

from rlfoundations.envs.serial import SerialVectorEnv
from rlfoundations.reference import forced

NATIVE_MIN_ENVS = 4
MUJOCO_EXTRA = "rlfoundations[mujoco]"


def needs_mujoco(spec: gym.envs.registration.EnvSpec | str) -> bool:
    """Whether the env is one of Gymnasium's MuJoCo robots (Hopper-v5, HalfCheetah-v5, ...)."""
    if isinstance(spec, str):
        spec = check_env_id(spec)
    entry = spec.entry_point if isinstance(spec.entry_point, str) else getattr(
        spec.entry_point, "__module__", "")
    return entry.startswith("gymnasium.envs.mujoco")


MUJOCO_ASSET_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)
"""Beginnings of MuJoCo warnings about Gymnasium's own model files, which a user can do
nothing about: from MuJoCo 4.2 HalfCheetah's ``settotalmass`` is deprecated (still applied:
the cheetah weighs 14 kg) and MuJoCo says so at every ``gym.make``, on the terminal and
appended to MUJOCO_LOG.TXT in the working directory."""


def quiet_asset_warnings() -> None:
    """Drop ``MUJOCO_ASSET_WARNINGS``; MuJoCo's other warnings still go to stderr, as its own
    handler prints them (but not into MUJOCO_LOG.TXT). A handler that someone else installed
    stays. Call it before making a MuJoCo env (``make_env`` and
    ``rlfoundations.evaluate.render_env`` do)."""
    import mujoco

    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


def _mujoco_warning(message: str) -> None:
    # Printed, not raised as a Python warning: it is called from inside MuJoCo's C code,
    # where an exception (warnings turned into errors) could not unwind.
    if not message.startswith(MUJOCO_ASSET_WARNINGS):
        print(f"WARNING: {message}", file=sys.stderr)


def prepare_rendering(env_id: str) -> None:
    """Defaults for rendering ``rgb_array`` frames on a machine without a screen; call it
    before ``gym.make(env_id, render_mode="rgb_array")``. A variable the user set is kept.

    * ``SDL_VIDEODRIVER=dummy``: else pygame (classic control) looks for a display.
    * ``MUJOCO_GL=egl`` for MuJoCo envs: unset, Gymnasium tries glfw first, which fails
      headless with "an OpenGL platform library has not been loaded" (measured here; osmesa
      fails too, EGL works). Gymnasium reads it when the renderer is made, so setting it
      after ``import mujoco`` still works.
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    if needs_mujoco(env_id):
        os.environ.setdefault("MUJOCO_GL", "egl")


OWN_NATIVE = ("Pendulum-v1",)
"""Env ids with a numpy batch of this package's own (``rlfoundations.envs.pendulum``)."""


def _native(env_id: str):
    """This package's numpy batch for ``env_id``, or None (none, or the reference paths
    forced: its reference is the serial loop over ``gym.make`` envs)."""
    if env_id in OWN_NATIVE and not forced():
        from rlfoundations.envs.pendulum import PendulumVectorEnv

        return PendulumVectorEnv
    return None


ALLOW_IMPORT_VAR = "RLF_ALLOW_IMPORT"
"""Environment variable: the modules (comma-separated) that an env id read from a file may
import; ``--allow-import`` sets it, so that worker processes inherit it."""


def allow_import(modules: list[str]) -> None:
    """Let env ids read from files import these modules (``--allow-import``)."""
    current = [m for m in os.environ.get(ALLOW_IMPORT_VAR, "").split(",") if m]
    os.environ[ALLOW_IMPORT_VAR] = ",".join(dict.fromkeys([*current, *modules]))


def check_trusted_env_id(env_id: object, where: str | os.PathLike[str]) -> str:
    """An env id read from a file (a received run's config.json): a string, and one that
    imports a module (Gymnasium's ``module:Env-v0``) only if the user allowed that module
    on the command line. A run directory from someone else must not make this program
    import whatever module is installed."""
    if not isinstance(env_id, str):
        raise ValueError(f"{where}: 'env' must be a string, got {env_id!r}")
    if ":" in env_id:
        module = env_id.partition(":")[0]
        allowed = os.environ.get(ALLOW_IMPORT_VAR, "").split(",")
        if module not in allowed:
            raise ValueError(f"{where}: env {env_id!r} would import the module {module!r}; "
                             "a run directory does not choose what is imported: pass "
                             f"--allow-import {module} if you trust it")
    return env_id


def check_env_id(env_id: str) -> gym.envs.registration.EnvSpec:
    """The registered spec of ``env_id``; Gymnasium's error plus a hint when unknown.

    ``"module:Env-v0"`` (Gymnasium's form for envs of another package) imports ``module``
    first, as ``gym.make`` does; worker processes find such envs by their id alone."""
    name = env_id
    if ":" in env_id:
        import importlib

        module, _, name = env_id.partition(":")
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ValueError(f"environment {env_id!r}: cannot import {module!r} ({exc})"
                             ) from None
    try:
        return gym.spec(name)
    except gym.error.Error as exc:
        raise ValueError(
            f"unknown environment {env_id!r}: {str(exc).rstrip('.?')}. "
            "Try CartPole-v1 or Pendulum-v1; "
            "`python -c \"import gymnasium; gymnasium.pprint_registry()\"` lists them all"
        ) from None


def check_spaces(env_id: str, observation_space, action_space) -> None:
    """What the policies take: a flat Box of observations; Discrete or flat Box actions.
    Anything else (Blackjack-v1's Tuple, a Dict) is a ValueError that says so."""
    obs_ok = isinstance(observation_space, gym.spaces.Box) and len(observation_space.shape) == 1
    act_ok = isinstance(action_space, gym.spaces.Discrete) or (
        isinstance(action_space, gym.spaces.Box) and len(action_space.shape) == 1)
    if not obs_ok or not act_ok:
        what = (f"observation space {observation_space}" if not obs_ok
                else f"action space {action_space}")
        raise ValueError(f"{env_id}: its {what} is not supported; rlfoundations trains on "
                         "flat Box observations with Discrete or flat Box actions (e.g. "
                         "CartPole-v1, Pendulum-v1)")


def make_env(env_id: str, num_envs: int = 1, native: bool | None = None,
             lean: bool = True, **kwargs) -> VectorEnv:
    """``num_envs`` copies of ``env_id`` as one Gymnasium vector env.

    ``native`` forces (True) or forbids (False) the numpy-batched implementation; None picks
    it when available and ``num_envs >= NATIVE_MIN_ENVS``. ``lean``: Hopper-v5 and Walker2d-v5
    step through ``rlfoundations.envs.lean`` (the same MDP bit for bit,
    less Python per step); False: Gymnasium's own step. Under ``RLF_REFERENCE``
    (``rlfoundations.reference``) both fast paths give way to their references: the serial
    loop instead of this package's Pendulum batch, Gymnasium's step instead of the lean one
    (Gymnasium's own CartPole batch is not one of ours and stays). The envs are not reset here:
    the rollout's first ``reset(seed=seed)`` seeds them (a SerialVectorEnv or Pendulum batch
    gives env i seed + i; Gymnasium's CartPoleVectorEnv draws all from one seeded RNG).
    """
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    spec = check_env_id(env_id)
    num_envs = int(num_envs)
    try:
        envs = _build(env_id, spec, num_envs, native, lean, kwargs)
    except (gym.error.DependencyNotInstalled, ImportError) as exc:
        if needs_mujoco(spec):
            raise ValueError(f"{env_id} needs MuJoCo, which is not installed: "
                             f"pip install '{MUJOCO_EXTRA}'") from None
        if not isinstance(exc, gym.error.DependencyNotInstalled):
            raise
        raise ValueError(f"{env_id} needs a package that is not installed: {exc}") from None
    if envs.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP) != AutoresetMode.NEXT_STEP:
        raise ValueError(f"{env_id}: expected NEXT_STEP autoreset, got "
                         f"{envs.metadata['autoreset_mode']}")
    return envs


def rng_states(envs: VectorEnv) -> list:
    """The numpy RNG states of a vector env's envs (JSON-able), to restore with
    :func:`set_rng_states`: per env where each env owns one (serial, Pendulum batch), else
    the vector env's own ``np_random`` (Gymnasium's CartPoleVectorEnv draws from it)."""
    own = getattr(envs, "rng_states", None)
    if own is not None:
        return own()
    return [envs.np_random.bit_generator.state]


def set_rng_states(envs: VectorEnv, states: list) -> None:
    own = getattr(envs, "set_rng_states", None)
    if own is not None:
        own(states)
    else:
        envs.np_random.bit_generator.state = states[0]


def _build(env_id: str, spec, num_envs: int, native: bool | None, lean: bool,
           kwargs: dict) -> VectorEnv:
    """The vector env itself: native batch, Gymnasium's vector entry point, or serial."""
    use_native = num_envs >= NATIVE_MIN_ENVS if native is None else native
    envs: VectorEnv | None = None
    if use_native:
        cls = _native(env_id)
        if cls is not None:
            envs = cls(num_envs=num_envs, **kwargs)
        elif spec.vector_entry_point is not None:
            envs = gym.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point",
                                **kwargs)
        elif native and env_id not in OWN_NATIVE:
            raise ValueError(f"{env_id} has no native batched implementation")
    if envs is None:
        if needs_mujoco(spec):
            quiet_asset_warnings()
            if lean and not forced():
                from rlfoundations.envs.lean import lean_spec

                spec = lean_spec(spec) or spec

        def thunk():
            env = gym.make(spec, disable_env_checker=True, **kwargs)
            try:
                check_spaces(env_id, env.observation_space, env.action_space)
            except ValueError:
                env.close()
                raise
            return env

        envs = SerialVectorEnv([thunk] * num_envs)
    return envs
