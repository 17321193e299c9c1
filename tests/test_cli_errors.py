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


# ------------------------------------------------------------ sizes and ranges of settings
@pytest.fixture
def no_algorithm(monkeypatch):
    """No algorithm is ever built: a check that let a size through fails the test here
    instead of allocating it (or training for 2**63 steps)."""
    from rlfoundations import trainer

    def never(*args, **kwargs):
        raise AssertionError("the algorithm was built: its networks would be allocated")

    for name in list(trainer.ALGORITHMS):
        monkeypatch.setitem(trainer.ALGORITHMS, name, never)


@pytest.fixture
def machine_of_8_gib(monkeypatch, no_algorithm):
    """This machine has 8 GiB available, whatever it has."""
    from rlfoundations import memory

    monkeypatch.setattr(memory, "available_bytes", lambda: 8 * 2**30)


@pytest.mark.parametrize("argv, words", [
    (["--env", "Pendulum-v1", "--log-std-init", "1e308"],
     "'log_std_init': input should be less than or equal to 2"),
    (["--log-std-init", "-21"], "'log_std_init': input should be greater than or equal to -20"),
    (["--num-envs", "100000"], "'num_envs': input should be less than or equal to 4096"),
    (["--eval-episodes", "5000"], "'eval_episodes': input should be less than or equal to 4096"),
    (["--total-timesteps", "99999999999999999999"],
     "'total_timesteps': input should be less than or equal to 9223372036854775807"),
    (["--checkpoint-every", str(2**63)], "'checkpoint_every'"),
])
def test_a_setting_out_of_its_range_writes_nothing(tmp_path, capsys, no_algorithm, argv,
                                                   words):
    run = tmp_path / "r"
    assert main(["train", "ppo", *argv, "--run-dir", str(run), "--quiet"]) == 2
    one_line(capsys, words)
    assert not run.exists()


@pytest.mark.parametrize("argv, part", [
    (["ppo", "--hidden", "1000000000"], "networks"),
    (["ppo", "--vf-hidden", "40000", "40000"], "networks"),
    (["a2c", "--n-steps", "100000000"], "rollout"),
    (["reinforce", "--episodes", "400000", "--episodes-per-update", "400000"], "rollout"),
])
def test_a_run_this_machine_cannot_hold_is_refused_with_the_estimate(
        tmp_path, capsys, machine_of_8_gib, argv, part):
    run = tmp_path / "r"
    assert main(["train", *argv, "--run-dir", str(run), "--quiet"]) == 2
    err = one_line(capsys, "settings: this run (", part, ") needs about",
                   "this machine has 8 GiB available", "make hidden")
    assert not run.exists(), err


def test_check_fits_names_what_and_both_sizes(monkeypatch):
    from rlfoundations import memory

    monkeypatch.setattr(memory, "available_bytes", lambda: 3 * 2**30)
    memory.check_fits("a replay buffer", 3 * 2**30)  # fits exactly
    with pytest.raises(ValueError, match=r"^a replay buffer of 10 needs about 12 GiB, this "
                                         r"machine has 3 GiB available; fewer$"):
        memory.check_fits("a replay buffer of 10", 12 * 2**30, "fewer")
    monkeypatch.setattr(memory, "available_bytes", lambda: None)
    memory.check_fits("anything", 10**30)  # unknown: nothing refused


def test_available_memory_is_read_on_this_machine():
    from rlfoundations.memory import available_bytes

    found = available_bytes()
    assert found is not None and 2**20 < found < 2**50


@pytest.mark.parametrize("algo, overrides", [
    ("reinforce", {}), ("reinforce", {"baseline": "value", "vf_hidden": (8, 16)}),
    ("ppo", {"env": "Pendulum-v1", "hidden": (32, 8)}),
    ("a2c", {"shared_trunk": True, "hidden": (16,)}),
])
def test_the_estimate_counts_the_parameters_the_algorithm_builds(algo, overrides):
    """The networks' part of the estimate, divided by the bytes per parameter, is the
    number of parameters of the networks the trainer builds."""
    from rlfoundations import memory
    from rlfoundations.trainer import Trainer, settings_for

    s = settings_for(algo, save=False, quiet=True, num_envs=1, eval_episodes=1,
                     **({"episodes_per_update": 1} if algo == "reinforce" else {}),
                     **({"batch_size": 32} if algo == "ppo" else {}), **overrides)
    t = Trainer(s)
    built = {id(p): p.numel() for m in t.agent.modules().values() for p in m.parameters()}
    obs = t.envs.single_observation_space.shape[0]
    space = t.envs.single_action_space
    discrete = hasattr(space, "n")
    parts = memory.training_bytes(s, obs, int(space.n) if discrete else space.shape[0],
                                  discrete, 500)
    t._close_envs()
    copies = memory.PARAMETER_COPIES + (memory.PPO_FAST_COPIES if algo == "ppo" else 0)
    assert parts["networks"] == sum(built.values()) * 4 * copies


def test_mdp_iterations_are_bounded_and_a_trace_is_estimated(capsys, monkeypatch):
    from rlfoundations import mdp, memory

    def never(*args, **kwargs):
        raise AssertionError("the solver ran: it would sweep (and trace) that many times")

    monkeypatch.setattr(mdp, "value_iteration", never)
    assert main(["mdp", "solve", "gridworld", "--iterations", "99999999999999999999"]) == 2
    one_line(capsys, "--iterations must be at most 2**63 - 1", "99999999999999999999")
    monkeypatch.setattr(memory, "available_bytes", lambda: 2**30)
    assert main(["mdp", "solve", "gridworld", "--iterations", str(10**9), "--show-trace"]) == 2
    one_line(capsys, "--show-trace of 1,000,000,000 sweeps on 25 states needs about 373 GiB",
             "1 GiB available")


# ------------------------------------------------------------ files that are not what they say
@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    from rlfoundations.trainer import train

    run = tmp_path_factory.mktemp("files") / "run"
    train("reinforce", env="CartPole-v1", episodes=2, eval_every=0, eval_episodes=1,
          run_dir=str(run), quiet=True)
    return run


def copy_run(src, dst):
    dst.mkdir()
    for f in src.iterdir():
        if f.is_file():
            (dst / f.name).write_bytes(f.read_bytes())
    return dst


@pytest.mark.parametrize("dtype, shape, words", [
    ("int32", None, "is int32, the policy's is float32"),
    ("float64", None, "is float64, the policy's is float32"),
    ("float32", (3,), "size mismatch"),
])
def test_a_model_tensor_of_another_dtype_or_shape_is_refused(finished, tmp_path, capsys,
                                                             dtype, shape, words):
    import torch
    from safetensors.torch import load_file, save_file

    run = copy_run(finished, tmp_path / "m")
    tensors = load_file(run / "model.safetensors")
    key = "policy.net.0.weight"
    tensors[key] = (tensors[key].to(getattr(torch, dtype)) if shape is None
                    else torch.zeros(shape))
    save_file(tensors, run / "model.safetensors")
    assert main(["eval", str(run), "--episodes", "1"]) == 2
    one_line(capsys, str(run / "model.safetensors"), words)


@pytest.fixture
def fifo(tmp_path):
    import os
    import signal

    path = tmp_path / "pipe.json"
    os.mkfifo(path)

    def blocked(*_):
        raise AssertionError("the FIFO was opened: reading it blocks")

    old = signal.signal(signal.SIGALRM, blocked)
    signal.alarm(10)
    yield path
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def test_an_mdp_file_that_is_not_a_regular_file_says_what_it_is(tmp_path, capsys, fifo):
    for path, kind in ((tmp_path, "a directory"), ("/dev/null", "a character device"),
                       (fifo, "a FIFO")):
        assert main(["mdp", "solve", str(path)]) == 2
        one_line(capsys, f"{path}: is {kind}", "not a regular file")
    assert main(["mdp", "solve", str(tmp_path / "missing.json")]) == 2
    one_line(capsys, "no such MDP file")


def test_a_run_file_that_is_a_fifo_is_named(finished, tmp_path, capsys, fifo):
    import os

    run = copy_run(finished, tmp_path / "f")
    (run / "config.json").unlink()
    os.replace(fifo, run / "config.json")
    assert main(["eval", str(run), "--episodes", "1"]) == 2
    one_line(capsys, f"{run / 'config.json'}: is a FIFO")


@pytest.mark.parametrize("content, words", [
    (b"\xff\xfe\x00garbage", "not UTF-8 text"),
    (b"a,b,c\n1,2,3\n", "no column 'kind'"),
    (b"kind,env_steps,wall_s,episode,return,length\nepisode,1,0.1,1,many,1\n",
     "line 2: return is 'many', not a number"),
    (b"kind,env_steps,wall_s,episode,return,length\nepisode,1,0.1,1,5,1,9,9\n",
     "line 2: 6 columns in the header"),
    (b"kind,env_steps,wall_s,episode,return,length\nepisode,1\n", "line 2: 6 columns"),
    (b"kind,env_steps,wall_s,episode,return,length\nepisode," + b"9" * 200_000, "not CSV"),
])
def test_a_garbage_progress_csv_is_one_line_naming_it(finished, tmp_path, capsys, content,
                                                      words):
    run = copy_run(finished, tmp_path / "p")
    (run / "progress.csv").write_bytes(content)
    assert main(["plot", str(run), "-o", str(tmp_path / "c.png")]) == 2
    one_line(capsys, str(run / "progress.csv"), words)


@pytest.mark.parametrize("command", [["eval"], ["plot"]])
def test_a_non_utf8_config_is_one_line_naming_it(finished, tmp_path, capsys, command):
    run = copy_run(finished, tmp_path / "c")
    (run / "config.json").write_bytes(b'{"env": "\xff"}')
    extra = ["--episodes", "1"] if command == ["eval"] else ["-o", str(tmp_path / "c.png")]
    assert main([*command, str(run), *extra]) == 2
    one_line(capsys, str(run / "config.json"), "not UTF-8 text")
