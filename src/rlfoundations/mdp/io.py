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

Reading a file takes two steps. :class:`MDPFile`, a pydantic model, checks each field on its
own (its type, its range, unique names), as the settings are checked (``settings.validate``);
then :func:`from_dict` applies the rules that tie fields together (indices within the states
and actions, array shapes (S, A), one of "transitions" and "P") and builds the
:class:`TabularMDP`. A malformed file raises ValueError with one line naming the file and the
field; so do a file that is not UTF-8, one nested too deeply for the parser, and sizes that
cannot fit (checked before anything is allocated: at most ``MAX_ENTRIES`` state-action pairs,
and ``MAX_ENTRIES`` entries for a dense "P").
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import numpy as np
import scipy.sparse as sp
from annotated_types import Ge, Interval, MinLen
from pydantic import (
    AllowInfNan,
    BaseModel,
    ConfigDict,
    Discriminator,
    PlainValidator,
    Strict,
    StrictBool,
    StrictInt,
    StrictStr,
    Tag,
    ValidationError,
    WrapValidator,
)
from pydantic_core import PydanticCustomError

from .model import TabularMDP

MAX_ENTRIES = 50_000_000  # S * A (and A * S * S for a dense P): 400 MB per float64 array
MAX_FILE_BYTES = 1 << 30  # 1 GiB of JSON

_MESSAGE = "mdp_field"  # pydantic's error type for the messages written here


def _says(message: str) -> WrapValidator:
    """Phrase a failed check of this value as ``message, got VALUE``.

    The innermost ``_says`` phrases an error: a message already written by one deeper
    in the value (a row of "transitions") passes through unchanged.
    """
    def wrap(value: Any, handler: Any) -> Any:
        try:
            return handler(value)
        except ValidationError as exc:
            if exc.errors()[0]["type"] == _MESSAGE:
                raise
            raise _message(f"{message}, got {value!r}") from None
    return WrapValidator(wrap)


def _message(text: str, entry: int | None = None) -> PydanticCustomError:
    """A message written here; ``entry``: the position of the bad entry of "transitions"."""
    return PydanticCustomError(_MESSAGE, "{text}", {"text": text, "entry": entry})


class Labels(NamedTuple):
    """"states" or "actions": how many, and their names (None when the file gives a count)."""

    size: int
    names: list[str] | None


def _labels(value: Any) -> Labels:
    if isinstance(value, bool) or value is None:
        raise _message(f"expected a list of names or a positive count, got {value!r}")
    if isinstance(value, int):
        if value < 1:
            raise _message(f"expected a positive count, got {value}")
        return Labels(value, None)
    if isinstance(value, list) and value and all(isinstance(x, str) for x in value):
        if len(set(value)) != len(value):
            raise _message("names must be unique")
        return Labels(len(value), list(value))
    raise _message(f"expected a non-empty list of names or a positive count, got {value!r}")


Number = Annotated[float, Strict(), AllowInfNan(False)]  # an int or a float, finite; no bool
Ref = StrictStr | StrictInt  # a state or an action: its name or its index
PositiveInt = Annotated[StrictInt, Ge(1)]


def _entry_length(entry: Any) -> str | None:
    return str(len(entry)) if isinstance(entry, list | tuple) else None


# One entry of "transitions": [s, a, s', P(s'|s,a)] or [s, a, s', P(s'|s,a), R(s,a,s')].
Transition = Annotated[Annotated[tuple[Ref, Ref, Ref, Number], Tag("4")]
                       | Annotated[tuple[Ref, Ref, Ref, Number, Number], Tag("5")],
                       Discriminator(_entry_length)]
_ENTRY_RULES = ("state must be a name or an index", "action must be a name or an index",
                "state must be a name or an index", "probability must be a finite number",
                "reward must be a finite number")


def _phrase_transitions(value: Any, handler: Any) -> Any:
    """Check "transitions" (in pydantic's core, no Python per entry but its length); phrase
    a failure, naming the first bad entry by its position."""
    try:
        return handler(value)
    except ValidationError as exc:
        if not isinstance(value, list) or not value:
            raise _message("expected a non-empty list of [s, a, s', prob(, reward)], "
                           f"got {value!r}") from None
        # where: (the entry's position,) or (its position, its length, the bad item's, ...)
        where = exc.errors()[0]["loc"]
        position = int(where[0])
        entry = value[position]
        if len(where) < 3:
            raise _message(f"expected [s, a, s', prob] or [s, a, s', prob, reward], "
                           f"got {entry!r}", entry=position) from None
        item = int(where[2])
        raise _message(f"{_ENTRY_RULES[item]}, got {entry[item]!r}", entry=position) from None


class MDPFile(BaseModel):
    """The fields of an MDP file, each checked on its own (see the module docstring).

    An optional field given as null is the same as one left out. "P", "R" and "initial"
    stay as given: their shapes depend on S and A, and numpy reads a large nested list faster
    than a per-entry check would.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    gamma: Annotated[float, Strict(), Interval(ge=0, le=1), _says("expected a number in [0, 1]")]
    states: Annotated[Labels, PlainValidator(_labels)]
    actions: Annotated[Labels, PlainValidator(_labels)]
    transitions: Annotated[list[Transition], MinLen(1),
                           WrapValidator(_phrase_transitions)] | None = None
    P: Any = None
    R: Any = None
    initial: Any = None
    terminal: Annotated[list[Annotated[Ref, _says("state must be a name or an index")]],
                        _says("expected a list of states")] | None = None
    action_mask: Annotated[list[list[StrictBool]],
                           _says("expected an (S, A) list of lists of true/false")] | None = None
    grid: Annotated[tuple[PositiveInt, PositiveInt],
                    _says("expected [rows, cols], two positive integers")] | None = None
    name: Annotated[StrictStr, _says("expected a string")] | None = None
    missing_mass: Annotated[Literal["error", "terminates"],
                            _says('expected "error" or "terminates"')] = "error"
    format: Any = None
    description: Any = None


class _Err:
    def __init__(self, where: str) -> None:
        self.where = where

    def __call__(self, field: str, msg: str) -> ValueError:
        return ValueError(f"{self.where}: field {field!r}: {msg}")


# An unknown field (often a typo) is said first: it explains a "missing" one.
_SAID_FIRST = {"extra_forbidden": 0, "missing": 1}


def read_fields(doc: Any, where: str = "<dict>") -> MDPFile:
    """``doc`` checked field by field; the first error as one line naming ``where`` and the
    field (an entry of "transitions" by its position: ``transitions[3]``)."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: expected a JSON object at the top level")
    try:
        return MDPFile.model_validate(doc)
    except ValidationError as exc:
        error = min(exc.errors(), key=lambda e: _SAID_FIRST.get(e["type"], 2))
    entry = error.get("ctx", {}).get("entry")
    field = str(error["loc"][0]) if entry is None else f"transitions[{entry}]"
    if error["type"] == "extra_forbidden":
        msg = f"unknown field; valid fields: {', '.join(sorted(MDPFile.model_fields))}"
    elif error["type"] == "missing":
        msg = "missing (required)"
    else:
        msg = error["msg"]
    raise _Err(where)(field, msg)


def from_dict(doc: Any, where: str = "<dict>") -> TabularMDP:
    """Build a TabularMDP from the parsed JSON document ``doc`` (see the module docstring)."""
    fields = read_fields(doc, where)
    err = _Err(where)
    S, A = fields.states.size, fields.actions.size
    _check_sizes(fields, err)
    P, R = _dynamics(fields, err)
    initial = None if fields.initial is None else _array(fields.initial, (S,), "initial", err)
    terminal = None
    if fields.terminal is not None:
        terminal = _indices(fields.terminal, fields.states, "state", "terminal", err)
    mask = None
    if fields.action_mask is not None:
        mask = _array(fields.action_mask, (S, A), "action_mask", err, dtype=bool)
    try:
        return TabularMDP(P, R, fields.gamma, initial=initial, state_names=fields.states.names,
                          action_names=fields.actions.names, terminal=terminal,
                          action_mask=mask, grid=fields.grid,
                          name=Path(where).stem if fields.name is None else fields.name,
                          missing_mass=fields.missing_mass)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _check_sizes(fields: MDPFile, err: _Err) -> None:
    """Refuse sizes that cannot fit before allocating (R, Q and the CSR index are S * A), and a
    file that gives both or neither of "transitions" and "P"."""
    S, A = fields.states.size, fields.actions.size
    if S * A > MAX_ENTRIES:
        raise err("states", f"{S} states x {A} actions = {S * A:,} state-action pairs is "
                  f"more than this reads ({MAX_ENTRIES:,})")
    if fields.P is not None and A * S * S > MAX_ENTRIES:
        raise err("P", f"a dense P of {A} x {S} x {S} = {A * S * S:,} entries is more than "
                  f"this reads ({MAX_ENTRIES:,}); give sparse 'transitions' instead")
    if (fields.transitions is None) == (fields.P is None):
        raise err("transitions", "give exactly one of 'transitions' or 'P'")


def _dynamics(fields: MDPFile, err: _Err) -> tuple[Any, np.ndarray]:
    """P (dense (A, S, S) or stacked CSR (S*A, S)) and R (S, A), from "P" or "transitions" and
    from "R" or the transitions' rewards (exactly one of each)."""
    S, A = fields.states.size, fields.actions.size
    if fields.transitions is None:
        P: Any = _array(fields.P, (A, S, S), "P", err)
        rewards = None
    else:
        P, rewards = _read_transitions(fields.transitions, fields.states, fields.actions, err)
    if rewards is not None:
        if fields.R is not None:
            raise err("R", "rewards are already in 'transitions' (5th entry); give one")
        return P, rewards
    if fields.R is None:
        raise err("R", "missing: give R (S, A) or rewards as the 5th entry of transitions")
    return P, _array(fields.R, (S, A), "R", err)


def _read_transitions(entries: list[Transition], states: Labels, actions: Labels,
                      err: _Err) -> tuple[sp.csr_matrix, np.ndarray | None]:
    """P as a stacked CSR (S*A, S), row s*A + a holding P(.|s,a), and, when the entries carry
    rewards, R(s,a) = sum_s' P(s'|s,a) R(s,a,s') (S, A); None when they do not."""
    n = len(entries[0])
    for i, entry in enumerate(entries):
        if len(entry) != n:
            raise err(f"transitions[{i}]", "every transition must have 4 entries, or every one 5")
    field = "transitions[{}]"
    s = _indices([entry[0] for entry in entries], states, "state", field, err)
    a = _indices([entry[1] for entry in entries], actions, "action", field, err)
    next_s = _indices([entry[2] for entry in entries], states, "state", field, err)
    prob = np.array([entry[3] for entry in entries])
    S, A = states.size, actions.size
    P = sp.csr_matrix((prob, (s * A + a, next_s)), shape=(S * A, S))
    if n == 4:
        return P, None
    reward = np.array([entry[4] for entry in entries])  # type: ignore[misc]
    return P, np.bincount(s * A + a, weights=prob * reward, minlength=S * A).reshape(S, A)


def _indices(refs: list[Any], labels: Labels, what: str, field: str, err: _Err) -> np.ndarray:
    """The indices of ``refs`` (names or indices of states or actions); an error names
    ``field``, with the entry's position in place of ``{}`` where it has one."""
    n = labels.size
    lookup = {name: i for i, name in enumerate(labels.names or ())}
    out = np.array([lookup.get(ref, -1) if isinstance(ref, str) else ref if 0 <= ref < n else -1
                    for ref in refs], dtype=np.int64)
    bad = np.flatnonzero(out < 0)
    if bad.size:
        i, ref = int(bad[0]), refs[bad[0]]
        raise err(field.format(i), f"unknown {what} {ref!r}" if isinstance(ref, str) else
                  f"{what} index {ref} is out of range 0..{n - 1}")
    return out


def _array(value: Any, shape: tuple[int, ...], field: str, err: _Err, dtype=np.float64):
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise err(field, f"expected a numeric array of shape {shape}") from None
    if arr.shape != shape:
        raise err(field, f"expected shape {shape}, got {arr.shape}")
    return arr


def load_json(path: str | os.PathLike) -> TabularMDP:
    """Read an MDP from a JSON file (format in the module docstring)."""
    from rlfoundations.runs import regular_file

    # a directory, /dev/null or a FIFO (which a read would block on) is named for what it is
    path = regular_file(path, f"no such MDP file: {path}")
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
