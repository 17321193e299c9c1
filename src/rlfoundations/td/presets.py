"""Per-MDP preset settings of the TD control algorithms (``rlfoundations/presets/td.json``).

The file maps a built-in MDP's name (``rlf mdp list``) to a ``matches`` block and one entry
per algorithm:

    {"frozenlake8x8": {"matches": {"name": "FrozenLake-v1", "states": 65, "actions": 4,
                                   "gamma": 0.99},
                       "q-learning": {"episodes": 20000, "alpha": 1.0, "omega": 0.6,
                                      "epsilon": "linear:1.0:0.05:10000"}, ...}}

An entry holds the settings that the algorithm needs on that MDP to meet the budgets of
docs/td.md (``episodes`` is the budget); ``learn_q`` and ``rlf td`` use it for every
setting the caller does not give. A TabularMDP gets the entry whose ``matches`` agree with
its name, size and discount (so a FrozenLake 8x8 at another gamma gets none).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

PRESET_SETTINGS = ("episodes", "alpha", "omega", "behaviour", "epsilon", "temperature", "n",
                   "q_init", "eval_every")
"""The settings a preset may hold (the others, runs and seed, are the experiment's)."""
MATCH_KEYS = ("name", "states", "actions", "gamma")


def builtin_td_presets() -> dict[str, dict[str, Any]]:
    """The package's presets, checked: {MDP name: {"matches": ..., algo: settings}}."""
    path = resources.files("rlfoundations") / "presets" / "td.json"
    data = json.loads(path.read_text())
    check_presets(data, "built-in td presets")
    return data


def check_presets(data: Any, where: str) -> None:
    """Refuse, in one line, a preset table whose keys or values are not valid."""
    from rlfoundations.td.control import CONTROL_ALGOS

    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object of MDP names")
    for mdp_name, entry in data.items():
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: {mdp_name}: expected an object of algorithms")
        match = entry.get("matches")
        if not isinstance(match, dict) or set(match) != set(MATCH_KEYS):
            raise ValueError(f"{where}: {mdp_name}: 'matches' must give exactly "
                             f"{', '.join(MATCH_KEYS)}")
        for algo, values in entry.items():
            if algo == "matches":
                continue
            if algo not in CONTROL_ALGOS:
                raise ValueError(f"{where}: {mdp_name}: unknown algorithm {algo!r}; choose "
                                 f"from {', '.join(CONTROL_ALGOS)}")
            check_settings(values, f"{where}: {mdp_name}: {algo}", algo)


def check_settings(values: Any, where: str, algo: str) -> dict[str, Any]:
    """``values`` as keyword arguments of ``learn_q`` (schedules parsed), checked by building
    the settings they give; one line naming ``where`` and the key otherwise."""
    from rlfoundations.td.control import ControlSettings

    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected an object of settings")
    unknown = sorted(set(values) - set(PRESET_SETTINGS))
    if unknown:
        raise ValueError(f"{where}: unknown setting {unknown[0]!r}; a preset may set "
                         f"{', '.join(PRESET_SETTINGS)}")
    kw = _parsed(values, where)
    try:
        ControlSettings(algo=algo, **kw).check()  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None
    return kw


def _parsed(values: dict[str, Any], where: str) -> dict[str, Any]:
    from rlfoundations.td.schedules import Schedule

    kw: dict[str, Any] = {}
    for key, value in values.items():
        if key in ("epsilon", "temperature") and isinstance(value, int | float) and \
                not isinstance(value, bool):
            value = Schedule(float(value))  # a number: a constant schedule
        elif key in ("epsilon", "temperature", "alpha") and isinstance(value, str):
            value = Schedule.parse(value)
        elif key in ("episodes", "n", "eval_every"):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"{where}: {key} must be an integer, got {value!r}")
        elif key in ("alpha", "omega", "q_init"):
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ValueError(f"{where}: {key} must be a number, got {value!r}")
            value = float(value)
        kw[key] = value
    return kw


def preset_for(mdp, algo: str, preset: str | None = None) -> dict[str, Any]:
    """The preset keyword arguments of ``learn_q`` for ``algo`` on ``mdp``: ``preset`` None
    picks the built-in entry whose ``matches`` fit ``mdp`` (none if none does), "none" picks
    none, a built-in MDP name picks its entry, and a path reads a JSON object of settings."""
    if preset == "none":
        return {}
    table = builtin_td_presets()
    if preset is None:
        for name, entry in table.items():
            m = entry["matches"]
            if (m["name"], m["states"], m["actions"]) == (mdp.name, mdp.S, mdp.A) and \
                    abs(m["gamma"] - mdp.gamma) < 1e-12:
                return _parsed(entry.get(algo, {}), f"built-in td preset {name}")
        return {}
    key = preset.lower().replace("_", "-")
    if key in table:
        return _parsed(table[key].get(algo, {}), f"built-in td preset {key}")
    path = Path(preset)
    if not path.is_file():
        raise FileNotFoundError(f"td preset {preset!r} is neither a file nor a built-in MDP "
                                f"preset ({', '.join(sorted(table))})")
    try:
        values = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"td preset file {path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"td preset file {path}: not valid JSON ({exc})") from None
    return check_settings(values, f"td preset file {path}", algo)
