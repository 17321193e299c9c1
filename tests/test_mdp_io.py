"""The JSON file format: round trip, the shipped example, and every malformed-field error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rlfoundations.mdp import examples as ex
from rlfoundations.mdp import from_dict, load_json, save_json, value_iteration

BASE = {
    "gamma": 0.9,
    "states": ["a", "b"],
    "actions": ["stay", "go"],
    "transitions": [["a", "stay", "a", 1.0, 0.0], ["a", "go", "b", 1.0, 1.0],
                    ["b", "stay", "b", 1.0, 2.0], ["b", "go", "a", 1.0, 0.0]],
}


def test_transitions_with_rewards():
    m = from_dict(BASE)
    assert (m.S, m.A) == (2, 2) and m.states() == ["a", "b"]
    np.testing.assert_allclose(m.R, [[0, 1], [2, 0]])
    V = value_iteration(m, tol=1e-10).V
    np.testing.assert_allclose(V, [1 + 0.9 * 20, 20.0], atol=1e-8)


def test_dense_P_and_R_form_and_indices():
    doc = {"gamma": 0.5, "states": 2, "actions": 1, "P": [[[0, 1], [1, 0]]], "R": [[1], [3]],
           "terminal": [], "initial": [1, 0], "grid": [1, 2]}
    m = from_dict(doc)
    np.testing.assert_allclose(m.dense_P(), [[[0, 1], [1, 0]]])
    assert m.grid == (1, 2) and m.initial.tolist() == [1.0, 0.0]


def test_round_trip(tmp_path):
    g = ex.gamblers(goal=8)
    path = tmp_path / "g.json"
    save_json(g, path)
    back = load_json(path)
    np.testing.assert_allclose(back.P.toarray(), g.P.toarray())
    np.testing.assert_allclose(back.R, g.R)
    assert back.terminal.tolist() == g.terminal.tolist()
    assert back.action_mask.tolist() == g.action_mask.tolist()
    np.testing.assert_allclose(value_iteration(back).V, value_iteration(g).V)
    assert [p.name for p in tmp_path.iterdir()] == ["g.json"]  # no temporary left


def test_shipped_recycling_robot():
    m = ex.make("recycling-robot")
    assert m.action_mask.tolist() == [[True, True, False], [True, True, True]]
    np.testing.assert_allclose(m.R[1], [0.6 * 2 + 0.4 * -3, 1.0, 0.0])


@pytest.mark.parametrize("patch, pattern", [
    ({"gamma": None}, r"field 'gamma': missing \(required\)"),
    ({"gamma": "x"}, r"field 'gamma': expected a number in \[0, 1\], got 'x'"),
    ({"gamma": 2}, r"field 'gamma': expected a number in \[0, 1\], got 2"),
    ({"states": []}, r"field 'states': expected a non-empty list of names or a positive count"),
    ({"states": 0}, r"field 'states': expected a positive count, got 0"),
    ({"states": ["a", "a"]}, r"field 'states': names must be unique"),
    ({"actions": True}, r"field 'actions': expected a list of names or a positive count"),
    ({"color": 1}, r"field 'color': unknown field; valid fields:"),
    ({"P": [[[1]]]}, r"field 'transitions': give exactly one of 'transitions' or 'P'"),
    ({"transitions": []}, r"field 'transitions': expected a non-empty list"),
    ({"transitions": [["a", "stay", "a"]]}, r"field 'transitions\[0\]': expected \[s, a, s', "),
    ({"transitions": [["a", "stay", "z", 1.0]]}, r"field 'transitions\[0\]': unknown state 'z'"),
    ({"transitions": [["a", 7, "a", 1.0]]},
     r"field 'transitions\[0\]': action index 7 is out of range 0..1"),
    ({"transitions": [["a", "stay", "a", "one"]]},
     r"field 'transitions\[0\]': probability must be a finite number, got 'one'"),
    ({"transitions": [["a", "stay", "a", 1.0, 0.0], ["a", "go", "b", 1.0]]},
     r"field 'transitions\[1\]': every transition must have 4 entries, or every one 5"),
    ({"R": [[0, 0], [0, 0]]}, r"field 'R': rewards are already in 'transitions'"),
    ({"initial": [1.0]}, r"field 'initial': expected shape \(2,\), got \(1,\)"),
    ({"terminal": "a"}, r"field 'terminal': expected a list of states, got 'a'"),
    ({"terminal": ["q"]}, r"field 'terminal': unknown state 'q'"),
    ({"action_mask": [[1, 1], [1, 1]]}, r"field 'action_mask': expected an \(S, A\) list"),
    ({"grid": [2]}, r"field 'grid': expected \[rows, cols\], two positive integers, got \[2\]"),
    ({"name": 5}, r"field 'name': expected a string, got 5"),
    ({"gamma": float("nan")}, r"field 'gamma': expected a number in \[0, 1\], got nan"),
    ({"gamma": True}, r"field 'gamma': expected a number in \[0, 1\], got True"),
    ({"transitions": [["a", "stay", "a", 1.0, 0.0], ["a", "go", "b", 1.0, float("inf")]]},
     r"field 'transitions\[1\]': reward must be a finite number, got inf"),
    ({"transitions": [["a", "stay", "a", 1.0, None]]},
     r"field 'transitions\[0\]': reward must be a finite number, got None"),
    ({"transitions": [[True, "stay", "a", 1.0]]},
     r"field 'transitions\[0\]': state must be a name or an index, got True"),
    ({"terminal": [1.5]}, r"field 'terminal': state must be a name or an index, got 1.5"),
    ({"missing_mass": "x"}, r"field 'missing_mass': expected \"error\" or \"terminates\""),
    ({"gamma": None, "gama": 0.9}, r"field 'gama': unknown field"),  # the typo is said first
])
def test_malformed_fields(patch, pattern):
    doc = dict(BASE)
    for k, v in patch.items():
        if v is None:
            doc.pop(k)
        else:
            doc[k] = v
    with pytest.raises(ValueError, match="^mdp.json: " + pattern):
        from_dict(doc, "mdp.json")


def test_null_is_an_optional_field_left_out():
    doc = dict(BASE, name=None, initial=None, terminal=None, action_mask=None, grid=None,
               P=None, R=None)
    m = from_dict(doc, "dir/robot.json")
    assert m.name == "robot" and not m.terminal.any() and m.grid is None
    np.testing.assert_allclose(m.R, from_dict(BASE).R)


def test_names_and_indices_mix_and_match():
    doc = dict(BASE, transitions=[[0, "stay", "a", 1.0, 0.0], ["a", 1, 1, 1.0, 1.0],
                                  ["b", 0, "b", 1.0, 2.0], [1, "go", 0, 1.0, 0.0]])
    m, ref = from_dict(doc), from_dict(BASE)
    assert (m.P != ref.P).nnz == 0
    np.testing.assert_array_equal(m.R, ref.R)


def test_missing_R_and_model_errors_name_the_file():
    doc = {"gamma": 0.9, "states": 1, "actions": 1, "transitions": [[0, 0, 0, 1.0]]}
    with pytest.raises(ValueError, match=r"^m.json: field 'R': missing: give R \(S, A\)"):
        from_dict(doc, "m.json")
    doc = {"gamma": 0.9, "states": 1, "actions": 1, "transitions": [[0, 0, 0, 0.5]],
           "R": [[0]]}
    with pytest.raises(ValueError, match=r"^m.json: P\(.\|s=0, a=0\) sums to 0.5, not 1"):
        from_dict(doc, "m.json")
    with pytest.raises(ValueError, match="expected a JSON object at the top level"):
        from_dict([1, 2], "m.json")


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such MDP file"):
        load_json(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"gamma": 0.9,\n "states": }')
    with pytest.raises(ValueError,
                       match=r"bad.json: not valid JSON \(line 2, column 12: Expecting value\)"):
        load_json(bad)
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps(BASE))
    assert load_json(ok).name == "ok"
