"""A JSON file format for small user MDPs (documented in docs/mdp.md).

    {
      "name": "recycling robot",             optional
      "gamma": 0.9,                           required, 0 <= gamma <= 1
      "states": ["high", "low"],              required: a list of unique names, or a count
      "actions": ["search", "wait", "recharge"],   required: names or a count
      "transitions": [                        required unless "P" is given:
        ["high", "search", "high", 0.9, 2.0], [s, a, s', P(s'|s,a)] or
        ...                                   [s, a, s', P(s'|s,a), R(s,a,s')];
      ],                                      s, a, s' as names or indices
      "P": [[[...]]],                         alternative: dense (A, S, S)
      "R": [[...]],                           (S, A); or rewards in transitions
      "initial": [0.5, 0.5],                  optional, (S,)
      "terminal": ["done"],                   optional, names or indices
      "action_mask": [[true, true, false], ...],   optional, (S, A)
      "grid": [rows, cols],                   optional, for drawing
      "missing_mass": "terminates"            optional: rows of P may sum to less than 1,
    }                                         the rest ends the episode (default "error")

A malformed file raises ValueError with one line naming the file and the field; so do a
file that is not UTF-8, one nested too deeply for the parser, and sizes that cannot fit
(checked before anything is allocated: at most ``MAX_ENTRIES`` state-action pairs, and
``MAX_ENTRIES`` entries for a dense "P").
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from .model import TabularMDP

MAX_ENTRIES = 50_000_000  # S * A (and A * S * S for a dense P): 400 MB per float64 array
MAX_FILE_BYTES = 1 << 30  # 1 GiB of JSON

FIELDS = {"name", "gamma", "states", "actions", "transitions", "P", "R", "initial",
          "terminal", "action_mask", "grid", "format", "description", "missing_mass"}


class _Err:
    def __init__(self, where: str) -> None:
        self.where = where

    def __call__(self, field: str, msg: str) -> ValueError:
        return ValueError(f"{self.where}: field {field!r}: {msg}")


def _labels(value: Any, field: str, err: _Err) -> tuple[int, list[str] | None]:
    if isinstance(value, bool) or value is None:
        raise err(field, f"expected a list of names or a positive count, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise err(field, f"expected a positive count, got {value}")
        return value, None
    if isinstance(value, list) and value and all(isinstance(x, str) for x in value):
        if len(set(value)) != len(value):
            raise err(field, "names must be unique")
        return len(value), list(value)
    raise err(field, f"expected a non-empty list of names or a positive count, got {value!r}")


def _index(x: Any, names: list[str] | None, n: int, field: str, what: str, err: _Err) -> int:
    if isinstance(x, str):
        if names is None or x not in names:
            raise err(field, f"unknown {what} {x!r}")
        return names.index(x)
    if isinstance(x, int) and not isinstance(x, bool):
        if not 0 <= x < n:
            raise err(field, f"{what} index {x} is out of range 0..{n - 1}")
        return x
    raise err(field, f"{what} must be a name or an index, got {x!r}")


def _array(value: Any, shape: tuple[int, ...], field: str, err: _Err, dtype=np.float64):
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise err(field, f"expected a numeric array of shape {shape}") from None
    if arr.shape != shape:
        raise err(field, f"expected shape {shape}, got {arr.shape}")
    return arr


def from_dict(doc: Any, where: str = "<dict>") -> TabularMDP:
    """Build a TabularMDP from the parsed JSON document ``doc`` (see the module docstring)."""
    err = _Err(where)
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: expected a JSON object at the top level")
    unknown = sorted(set(doc) - FIELDS)
    if unknown:
        raise err(unknown[0], f"unknown field; valid fields: {', '.join(sorted(FIELDS))}")
    for key in ("gamma", "states", "actions"):
        if key not in doc:
            raise err(key, "missing (required)")
    g = doc["gamma"]
    if isinstance(g, bool) or not isinstance(g, int | float) or not 0 <= g <= 1:
        raise err("gamma", f"expected a number in [0, 1], got {g!r}")
    S, states = _labels(doc["states"], "states", err)
    A, actions = _labels(doc["actions"], "actions", err)
    if S * A > MAX_ENTRIES:  # refuse before allocating (R, Q, the CSR index are S * A)
        raise err("states", f"{S} states x {A} actions = {S * A:,} state-action pairs is "
                  f"more than this reads ({MAX_ENTRIES:,})")
    if "P" in doc and A * S * S > MAX_ENTRIES:
        raise err("P", f"a dense P of {A} x {S} x {S} = {A * S * S:,} entries is more than "
                  f"this reads ({MAX_ENTRIES:,}); give sparse 'transitions' instead")
    has_t, has_p = "transitions" in doc, "P" in doc
    if has_t == has_p:
        raise err("transitions", "give exactly one of 'transitions' or 'P'")
    R3 = None
    if has_p:
        P: Any = _array(doc["P"], (A, S, S), "P", err)
    else:
        rows = doc["transitions"]
        if not isinstance(rows, list) or not rows:
            raise err("transitions", "expected a non-empty list of [s, a, s', prob(, reward)]")
        ss, aa, nn, pp, rr = [], [], [], [], []
        with_r = None
        for i, t in enumerate(rows):  # the file is a list of entries: read each once
            f = f"transitions[{i}]"
            if not isinstance(t, list) or len(t) not in (4, 5):
                raise err(f, f"expected [s, a, s', prob] or [s, a, s', prob, reward], got {t!r}")
            if with_r is None:
                with_r = len(t) == 5
            elif with_r != (len(t) == 5):
                raise err(f, "every transition must have 4 entries, or every one 5")
            ss.append(_index(t[0], states, S, f, "state", err))
            aa.append(_index(t[1], actions, A, f, "action", err))
            nn.append(_index(t[2], states, S, f, "state", err))
            for k, what in ((3, "probability"), (4, "reward")) if with_r else ((3, "probability"),):
                v = t[k]
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise err(f, f"{what} must be a finite number, got {v!r}")
            pp.append(float(t[3]))
            rr.append(float(t[4]) if with_r else 0.0)
        s, a, n = np.array(ss), np.array(aa), np.array(nn)
        P = sp.csr_matrix((np.array(pp), (s * A + a, n)), shape=(S * A, S))
        if with_r:
            if "R" in doc:
                raise err("R", "rewards are already in 'transitions' (5th entry); give one")
            prob = np.array(pp)
            R3 = np.bincount(s * A + a, weights=prob * np.array(rr), minlength=S * A)
            R3 = R3.reshape(S, A)
    if R3 is not None:
        R = R3
    elif "R" in doc:
        R = _array(doc["R"], (S, A), "R", err)
    else:
        raise err("R", "missing: give R (S, A) or rewards as the 5th entry of transitions")
    initial = None
    if "initial" in doc:
        initial = _array(doc["initial"], (S,), "initial", err)
    terminal = None
    if "terminal" in doc:
        t = doc["terminal"]
        if not isinstance(t, list):
            raise err("terminal", f"expected a list of states, got {t!r}")
        terminal = np.array([_index(x, states, S, "terminal", "state", err) for x in t],
                            dtype=np.int64)
    mask = None
    if "action_mask" in doc:
        m = doc["action_mask"]
        ok = isinstance(m, list) and all(isinstance(r, list) and
                                         all(isinstance(x, bool) for x in r) for r in m)
        if not ok:
            raise err("action_mask", "expected an (S, A) list of lists of true/false")
        mask = _array(m, (S, A), "action_mask", err, dtype=bool)
    grid = doc.get("grid")
    if grid is not None and not (isinstance(grid, list) and len(grid) == 2 and
                                 all(isinstance(x, int) and not isinstance(x, bool) and x >= 1
                                     for x in grid)):
        raise err("grid", f"expected [rows, cols], two positive integers, got {grid!r}")
    name = doc.get("name", Path(where).stem)
    if not isinstance(name, str):
        raise err("name", f"expected a string, got {name!r}")
    missing = doc.get("missing_mass", "error")
    if missing not in ("error", "terminates"):
        raise err("missing_mass", f"expected \"error\" or \"terminates\", got {missing!r}")
    try:
        return TabularMDP(P, R, float(g), initial=initial, state_names=states,
                          action_names=actions, terminal=terminal, action_mask=mask,
                          grid=None if grid is None else tuple(grid), name=name,
                          missing_mass=missing)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_json(path: str | os.PathLike) -> TabularMDP:
    """Read an MDP from a JSON file (format in the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such MDP file: {path}")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise ValueError(f"{path}: {size:,} bytes is more than this reads "
                         f"({MAX_FILE_BYTES:,})")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                         f"offset {exc.start}); save it as UTF-8 JSON") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: "
                         f"{exc.msg})") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply to be an MDP file") from None
    return from_dict(doc, str(path))


def to_dict(mdp: TabularMDP) -> dict[str, Any]:
    """The JSON document of ``mdp`` in the "transitions" form (R(s,a) given as "R")."""
    coo = mdp.P.tocoo()
    s, a = np.divmod(coo.row, mdp.A)
    keep = coo.data != 0
    doc: dict[str, Any] = {
        "name": mdp.name,
        "gamma": mdp.gamma,
        "states": mdp.states() if mdp.state_names else mdp.S,
        "actions": mdp.actions() if mdp.action_names else mdp.A,
        "transitions": [[int(x), int(y), int(z), float(p)] for x, y, z, p in
                        zip(s[keep], a[keep], coo.col[keep], coo.data[keep], strict=True)],
        "R": mdp.R.tolist(),
        "initial": mdp.initial.tolist(),
    }
    if mdp.terminal.any():
        doc["terminal"] = np.flatnonzero(mdp.terminal).tolist()
    if mdp.has_mask or not mdp.action_mask.all():
        doc["action_mask"] = mdp.action_mask.tolist()
    if mdp.grid is not None:
        doc["grid"] = list(mdp.grid)
    if mdp.missing_mass != "error":
        doc["missing_mass"] = mdp.missing_mass
    return doc


def save_json(mdp: TabularMDP, path: str | os.PathLike) -> None:
    """Write ``mdp`` as JSON, atomically (a temporary file, then os.replace)."""
    from rlfoundations.runs import atomic_write

    atomic_write(path, json.dumps(to_dict(mdp), indent=1) + "\n")
