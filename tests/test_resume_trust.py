"""A resume trusts nothing in the files it reads: a checkpoint's counters, its tensors, and
an edited config.json are checked before anything is written, and each bad case is one
line that names the file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from rlfoundations import checkpoint
from rlfoundations.checkpoint import CHECKPOINT_FILE
from rlfoundations.cli import main
from rlfoundations.runs import MODEL_FILE
from rlfoundations.trainer import resume, train


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("trust") / "run"
    train("reinforce", env="CartPole-v1", episodes=6, eval_every=0, eval_episodes=1,
          run_dir=str(run), quiet=True)
    return run


def copy_run(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        if f.is_file():
            (dst / f.name).write_bytes(f.read_bytes())
    return dst


def edit_checkpoint(run: Path, state_edit=None, tensor_edit=None) -> None:
    tensors, state = checkpoint.load(run / CHECKPOINT_FILE)
    if state_edit:
        state_edit(state)
    if tensor_edit:
        tensor_edit(tensors)
    checkpoint.save(run / CHECKPOINT_FILE, tensors, state)


def refused(run: Path, words: str, capsys) -> str:
    assert main(["train", "--resume", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rlf: error: ") and "\n" not in err, err
    assert words in err, err
    return err


def test_an_untouched_run_resumes(finished, tmp_path):
    run = copy_run(finished, tmp_path / "ok")
    assert resume(run, quiet=True)["episodes"] == 6


@pytest.mark.parametrize("edit, words", [
    (lambda s: s["run"].update(env_steps=10**9), "env steps"),
    (lambda s: s["run"].update(env_steps=-100), "env_steps is -100, not a count"),
    (lambda s: s["agent"].update(env_steps=10**9) or s["run"].update(env_steps=10**9),
     "its last update row is at"),
    (lambda s: s.update(progress_rows=10**12), "which holds"),
    (lambda s: s["run"].update(updates=3), "update rows"),
    (lambda s: s["agent"].update(episodes=349), "episode rows"),
    (lambda s: s["run"].update(updates="many"), "updates is 'many', not a count"),
])
def test_counters_that_disagree_are_refused(finished, tmp_path, capsys, edit, words):
    run = copy_run(finished, tmp_path / "counters")
    edit_checkpoint(run, state_edit=edit)
    before = {f.name: f.read_bytes() for f in run.iterdir()}
    err = refused(run, words, capsys)
    assert str(run / CHECKPOINT_FILE) in err
    assert {f.name: f.read_bytes() for f in run.iterdir()} == before  # nothing written


def test_a_checkpoint_of_nan_weights_is_refused_and_the_model_kept(finished, tmp_path, capsys):
    run = copy_run(finished, tmp_path / "nan")

    def poison(tensors):
        key = next(k for k in tensors if k.startswith("policy."))
        tensors[key] = torch.full_like(tensors[key], float("nan"))

    edit_checkpoint(run, tensor_edit=poison)
    model = (run / MODEL_FILE).read_bytes()
    refused(run, "non-finite values", capsys)
    assert (run / MODEL_FILE).read_bytes() == model


@pytest.mark.parametrize("edit, words", [
    (lambda s: s["run"].update(colour="blue"), "unknown key 'colour' in the trainer's state"),
    (lambda s: s["run"].pop("train_s"), "the trainer's state has no 'train_s'"),
    (lambda s: s["run"].update(train_s="long"),
     "in the trainer's state, train_s is 'long' (input should be a valid number)"),
    (lambda s: s["run"].update(solved_at=[1, 2, 3]), "solved_at"),
    (lambda s: s.update(run=[1, 2]), "the trainer's state is a JSON list, not an object"),
])
def test_a_run_state_of_other_keys_or_types_is_refused(finished, tmp_path, capsys, edit, words):
    """The trainer's bookkeeping in a checkpoint: exactly RunState's fields, each of its type
    (an unknown key was a TypeError from RunState.__init__, a missing one silently its
    default)."""
    run = copy_run(finished, tmp_path / "state")
    edit_checkpoint(run, state_edit=edit)
    before = {f.name: f.read_bytes() for f in run.iterdir()}
    err = refused(run, words, capsys)
    assert str(run / CHECKPOINT_FILE) in err
    assert {f.name: f.read_bytes() for f in run.iterdir()} == before


def test_a_checkpoint_tensor_of_another_dtype_is_refused(finished, tmp_path, capsys):
    run = copy_run(finished, tmp_path / "dtype")
    edit_checkpoint(run, tensor_edit=lambda t: t.update(
        {"policy.net.0.weight": t["policy.net.0.weight"].double()}))
    err = refused(run, "tensor policy.net.0.weight is float64, the policy's is float32", capsys)
    assert str(run / CHECKPOINT_FILE) in err


@pytest.mark.parametrize("content, words", [
    (b"\xff\xfe\x00", "not UTF-8 text"),
    (b"kind,env_steps,wall_s,episode,return,length\nepisode,x,0,1,1,1\n",
     "line 2: env_steps is 'x', not a number"),
])
def test_a_garbage_progress_csv_is_refused_naming_it(finished, tmp_path, capsys, content, words):
    run = copy_run(finished, tmp_path / "progress")
    (run / "progress.csv").write_bytes(content)
    err = refused(run, words, capsys)
    assert str(run / "progress.csv") in err
    assert (run / "progress.csv").read_bytes() == content


@pytest.mark.parametrize("edit, words", [
    (lambda c: c.update(seed=7), "setting 'seed' is 7, but checkpoint.safetensors was "
                                 "written with 0"),
    (lambda c: c.update(lr=0.5), "setting 'lr' is 0.5"),
    (lambda c: c.update(colour="blue"), "unknown key 'colour'"),
])
def test_an_edited_config_is_refused(finished, tmp_path, capsys, edit, words):
    run = copy_run(finished, tmp_path / "config")
    config = json.loads((run / "config.json").read_text())
    edit(config)
    (run / "config.json").write_text(json.dumps(config))
    err = refused(run, words, capsys)
    assert "config.json" in err


@pytest.mark.parametrize("content, words", [
    (b"[1, 2, 3]", "expected a JSON object of settings, got a JSON list"),
    (b"\xff\xfe{}", "not UTF-8 text"),
    (b"{\"algo\": ", "not valid JSON"),
])
def test_a_malformed_config_is_one_line_naming_it(finished, tmp_path, capsys, content, words):
    run = copy_run(finished, tmp_path / "malformed")
    (run / "config.json").write_bytes(content)
    err = refused(run, words, capsys)
    assert str(run / "config.json") in err


# ------------------------------------------------------------ env ids that import modules
@pytest.fixture
def no_allowed_imports(monkeypatch):
    from rlfoundations.envs import ALLOW_IMPORT_VAR

    monkeypatch.delenv(ALLOW_IMPORT_VAR, raising=False)


@pytest.mark.parametrize("command", [["eval"], ["train", "--resume"]])
def test_a_received_run_imports_no_module_unless_allowed(finished, tmp_path, capsys, command,
                                                         no_allowed_imports):
    """``"env": "this:CartPole-v1"`` in a received config.json would import ``this`` (and
    print the Zen of Python): refused, one line, unless --allow-import names the module."""
    import sys

    run = copy_run(finished, tmp_path / "received")
    config = json.loads((run / "config.json").read_text())
    config["env"] = "this:CartPole-v1"
    (run / "config.json").write_text(json.dumps(config))
    sys.modules.pop("this", None)
    err = refused(run, "would import the module 'this'", capsys) if command[0] == "train" \
        else None
    if command[0] == "eval":
        assert main(["eval", str(run), "--episodes", "1"]) == 2
        err = capsys.readouterr().err.strip()
        assert "would import the module 'this'" in err and "\n" not in err
    assert "--allow-import this" in err and "this" not in sys.modules
    assert main([*command, str(run), "--allow-import", "this", *(
        ["--episodes", "1"] if command[0] == "eval" else [])]) in (0, 2)
    assert "this" in sys.modules  # imported once the user said so


def test_a_sweep_resumes_its_own_module_env(tmp_path, no_allowed_imports):
    """A sweep's env id comes from its own command line: its resumed jobs may import it."""
    from rlfoundations.experiments.sweep import Job, _run_job

    job = Job("reinforce", {"env": "tests.faulty_envs:Raising-v0", "episodes": 2,
                            "eval_every": 0, "eval_episodes": 1}, "x", 0, str(tmp_path / "j"))
    first = _run_job(job)
    assert (tmp_path / "j" / CHECKPOINT_FILE).is_file(), first
    again = _run_job(job)
    assert "would import" not in str(again.get("error", "")), again
