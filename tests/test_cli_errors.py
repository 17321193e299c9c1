"""Small mistakes on the command line, and an env that raises: one line, exit 2, nothing
written where the user did not ask for it."""

from __future__ import annotations

import json

import pytest

from rlfoundations.cli import main

RAISING = "tests.faulty_envs:Raising-v0"


def one_line(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("rlf: error: ") and "\n" not in err and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


def test_train_with_no_algorithm_is_an_error(capsys):
    assert main(["train"]) == 2
    one_line(capsys, "needs an algorithm", "reinforce", "--resume")
    assert main(["train", "--help"]) == 0


def test_a_group_of_commands_has_help(capsys):
    assert main(["mdp", "--help"]) == 0
    out = capsys.readouterr().out
    assert "rlf mdp list" in out and "rlf mdp solve" in out and "unknown" not in out


@pytest.mark.parametrize("argv, option", [
    (["mdp", "solve", "gridworld", "--plot", "{tmp}/missing/dir/x.png"], "--plot"),
    (["plot", "{tmp}", "-o", "{tmp}/missing/c.png"], "--output"),
    (["eval", "{tmp}", "--gif", "{tmp}/missing/e.gif"], "--gif"),
])
def test_an_output_file_in_a_missing_folder_creates_nothing(tmp_path, capsys, argv, option):
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    one_line(capsys, option, "does not exist")
    assert not (tmp_path / "missing").exists()


def test_an_empty_run_dir_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "reinforce", "--run-dir", "", "--episodes", "2"]) == 2
    one_line(capsys, "run_dir is empty")
    assert not (tmp_path / "runs").exists()


def test_an_env_that_raises_in_training_is_one_line_and_the_run_is_kept(tmp_path, capsys):
    run = tmp_path / "r"
    assert main(["train", "reinforce", "--env", RAISING, "--episodes", "100", "--eval-every",
                 "0", "--eval-episodes", "2", "--run-dir", str(run), "--quiet"]) == 2
    one_line(capsys, "training stopped: RuntimeError: the simulator lost its state",
             str(run))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["error"].startswith("RuntimeError") and summary["episodes"] == 30
