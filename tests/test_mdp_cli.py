"""`rlf mdp list` and `rlf mdp solve`, called through the dispatcher."""

from __future__ import annotations

import json

import pytest

from rlfoundations.cli import main


def _json(capsys, *argv):
    assert main(["mdp", "solve", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_list(capsys):
    assert main(["mdp", "list"]) == 0
    out = capsys.readouterr().out
    for name in ("three-state", "gridworld", "small-gridworld", "gamblers", "taxi"):
        assert name in out
    assert main(["mdp", "list", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["gridworld"]["states"] == 25


def test_exercise_three_sweeps_by_machine(capsys):
    assert main(["mdp", "solve", "three-state", "--iterations", "3", "--show-trace"]) == 0
    out = capsys.readouterr().out
    for k in ("V_1", "V_2", "V_3"):
        assert k in out
    for v in ("0.9500", "1.4400", "3.8000", "1.3550", "2.9952", "5.4200"):
        assert v in out


def test_exercise_json_trace(capsys):
    doc = _json(capsys, "three-state", "--iterations", "3", "--show-trace")
    assert set(doc) >= {"V", "Q", "policy", "iterations", "residual", "trace"}
    assert doc["iterations"] == 3
    assert doc["trace"][3] == pytest.approx([1.355, 2.9952, 5.42])
    assert "trace" not in _json(capsys, "three-state")


def test_gridworld_json_reproduces_fig_3_5(capsys):
    doc = _json(capsys, "gridworld")
    V = doc["V"]
    assert V[1] == pytest.approx(24.419, abs=5e-4)
    assert V[0] == pytest.approx(21.977, abs=5e-4)
    assert V[24] == pytest.approx(11.68, abs=5e-3)
    assert len(doc["Q"]) == 25 and len(doc["policy"][0]) == 4


def test_evaluate_uniform_gridworld_fig_3_2(capsys):
    doc = _json(capsys, "gridworld", "--method", "evaluate")
    assert doc["V"][0] == pytest.approx(3.3090, abs=5e-5)
    assert doc["policy"][0] == [0.25] * 4


def test_gridworld_drawn_as_grid(capsys):
    assert main(["mdp", "solve", "small-gridworld", "--method", "policy-iteration"]) == 0
    out = capsys.readouterr().out
    assert "4x4 grid" in out and "-3.000" in out and "↑" in out


def test_gamma_override_and_softmax_policy(capsys):
    doc = _json(capsys, "three-state", "--gamma", "0")
    assert doc["gamma"] == 0 and doc["V"] == pytest.approx([0.5, 0.0, 2.0])
    doc = _json(capsys, "three-state", "--method", "evaluate", "--policy", "softmax",
                "--temperature", "0.5")
    assert all(0 < p < 1 for row in doc["policy"] for p in row)
    greedy = _json(capsys, "three-state", "--method", "evaluate", "--policy", "greedy")
    assert greedy["V"] == pytest.approx([15.41939, 17.56098, 20.0], abs=1e-4)


def test_masked_actions_are_null_in_json(capsys):
    doc = _json(capsys, "recycling-robot", "--method", "modified-policy-iteration")
    assert doc["Q"][0][2] is None and doc["policy"][0][2] == 0.0


def test_solve_json_file(tmp_path, capsys):
    path = tmp_path / "two.json"
    path.write_text(json.dumps({"gamma": 0.5, "states": ["a", "b"], "actions": 1,
                                "transitions": [["a", 0, "b", 1.0, 1.0], ["b", 0, "b", 1.0, 0.0]]}))
    doc = _json(capsys, str(path), "--tol", "1e-10")
    assert doc["V"] == pytest.approx([1.0, 0.0], abs=1e-9)


@pytest.mark.parametrize("argv, pattern", [
    (["nope"], "unknown MDP 'nope': not a built-in name"),
    (["missing.json"], "no such MDP file: missing.json"),
    (["gridworld", "--gamma", "1.5"], r"gamma must be in \[0, 1\], got 1.5"),
    (["gridworld", "--tol", "-1"], "--tol must be a finite number >= 0, got -1"),
    (["gridworld", "--iterations", "-1"], "--iterations must be >= 0, got -1"),
    (["gridworld", "--method", "evaluate", "--policy", "softmax", "--temperature", "0"],
     r"temperature must be > 0"),
])
def test_bad_input_is_one_line_exit_2(capsys, argv, pattern):
    import re

    assert main(["mdp", "solve", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rlf: error: ") and err.count("\n") == 1
    assert re.search(pattern, err)
