"""Training settings shared by every algorithm, and per-environment presets.

Each algorithm has a settings dataclass deriving from ``TrainSettings``; the CLI builds
its options from the fields and their docstrings (tyro), the Python API takes them as
keyword arguments. Presets (``rlfoundations/presets/<algo>.json``, in the spirit of RL
Zoo's yaml) hold per-environment values, used by default; a user's preset file is checked
field by field.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

# Targets for envs whose Gymnasium spec has no reward_threshold.
DEFAULT_TARGETS = {"Pendulum-v1": -200.0}


@dataclass
class TrainSettings:
    """Settings every algorithm has."""

    env: str = "CartPole-v1"
    """Gymnasium environment id."""
    preset: str | None = None
    """Preset: an env id of the built-in presets, a JSON file of settings, or 'none'
    (default: the built-in preset for --env, if there is one)."""
    seed: int = 0
    """Seed of the networks, the action sampling and the envs (evaluation envs: seed + 10000)."""
    num_envs: int = 1
    """Environments stepped together as one batch."""
    gamma: float = 0.99
    """Discount factor, in [0, 1]."""
    lr: float = 1e-3
    """Adam learning rate (> 0)."""
    policy: Literal["auto", "categorical", "gaussian"] = "auto"
    """Policy family: auto picks Categorical for Discrete actions, Gaussian for Box."""
    hidden: tuple[int, ...] | None = None
    """Hidden layer sizes of the policy (default: 64 64 for Discrete, 64 for Box)."""
    activation: Literal["relu", "tanh"] = "relu"
    """Hidden-layer activation."""
    log_std_init: float = 0.0
    """Initial log standard deviation of a Gaussian policy (exercise 3: 0)."""
    eval_every: int = 4096
    """Evaluate every this many env steps (0: only at the end)."""
    eval_episodes: int = 20
    """Episodes per evaluation, deterministic policy, on separate seeded envs."""
    target: float | None = None
    """Evaluation mean that counts as solved (default: the env's reward_threshold)."""
    stop_when_solved: bool = False
    """Stop as soon as an evaluation reaches the target."""
    run_dir: str | None = None
    """Where to write the run (default: RUNS_ROOT/ALGO-ENV-sSEED-TIME)."""
    runs_root: str = "runs"
    """Parent folder of the default run directory."""
    save: bool = True
    """Write the run directory (config, progress, model, plot)."""
    quiet: bool = False
    """No progress bar."""
    torch_threads: int = 1
    """torch intra-op threads (one is fastest for these small networks)."""

    def validate(self) -> None:
        """Raise ValueError naming the first setting out of range."""
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        require(self, "> 0", "lr")
        require(self, ">= 1", "num_envs", "eval_episodes", "torch_threads")
        require(self, ">= 0", "eval_every")
        if self.hidden is not None and (not self.hidden or any(h < 1 for h in self.hidden)):
            raise ValueError(f"hidden must be one or more positive layer sizes, "
                             f"got {list(self.hidden)}")


def require(obj, rule: str, *names: str) -> None:
    """Check that each named setting of ``obj`` satisfies ``rule`` ("> 0", ">= 0" or ">= 1");
    None counts as unset and passes. Raises ValueError naming the first that does not."""
    tests = {"> 0": lambda v: v > 0, ">= 0": lambda v: v >= 0, ">= 1": lambda v: v >= 1}
    for name in names:
        value = getattr(obj, name)
        if value is not None and not tests[rule](value):
            raise ValueError(f"{name} must be {rule}, got {value}")


def _type_ok(value, tp) -> bool:
    """Whether a JSON value fits a dataclass field's type (ints are floats too)."""
    origin = typing.get_origin(tp)
    if tp is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, t) for t in typing.get_args(tp))
    if origin is Literal:
        return value in typing.get_args(tp)
    if origin is tuple:
        return isinstance(value, list | tuple) and all(
            _type_ok(v, typing.get_args(tp)[0]) for v in value)
    if tp is type(None):
        return value is None
    if tp is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, tp)


def check_overrides(cls: type, values: dict, where: str) -> dict:
    """Check keys and types of ``values`` against the dataclass ``cls``; tuples from lists."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    out = {}
    for key, value in values.items():
        name = key.replace("-", "_")
        if name not in fields:
            raise ValueError(f"{where}: unknown setting {key!r} for {cls.__name__}; "
                             f"valid: {', '.join(sorted(fields))}")
        if not _type_ok(value, hints[name]):
            tp = hints[name]
            tp_name = tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")
            raise TypeError(f"{where}: setting {key!r} must be {tp_name}, "
                            f"got {value!r} ({type(value).__name__})")
        out[name] = tuple(value) if isinstance(value, list) else value
    return out


def builtin_presets(algo: str) -> dict[str, dict]:
    """The package's presets for ``algo``: {env id: {setting: value}}."""
    path = resources.files("rlfoundations") / "presets" / f"{algo}.json"
    if not path.is_file():
        return {}
    return json.loads(path.read_text())


def load_preset(cls: type, algo: str, env: str, preset: str | None) -> dict:
    """The preset values for (algo, env): ``preset`` None picks the package's for ``env``
    (none if it has none), "none" picks none, a name picks a built-in env entry, and a
    path reads a JSON object of settings."""
    if preset == "none":
        return {}
    builtin = builtin_presets(algo)
    if preset is None:
        values, where = builtin.get(env, {}), f"built-in {algo} preset for {env}"
    elif preset in builtin:
        values, where = builtin[preset], f"built-in {algo} preset {preset}"
    else:
        path = Path(preset)
        if not path.is_file():
            raise FileNotFoundError(
                f"preset {preset!r} is neither a file nor a built-in {algo} preset "
                f"({', '.join(sorted(builtin)) or 'none'})")
        try:
            values = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"preset file {path}: not valid JSON ({exc})") from None
        if not isinstance(values, dict):
            raise ValueError(f"preset file {path}: expected a JSON object of settings")
        where = f"preset file {path}"
    return check_overrides(cls, values, where)


def make_settings(cls: type, algo: str, **overrides):
    """``cls`` filled from its defaults, then the preset for the env, then ``overrides``."""
    overrides = check_overrides(cls, overrides, "settings") if overrides else {}
    env = overrides.get("env", cls.env)
    preset_values = load_preset(cls, algo, env, overrides.get("preset"))
    preset_values.pop("preset", None)
    settings = cls(**{**preset_values, **overrides})
    settings.validate()
    return settings
