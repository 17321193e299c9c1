import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rlfoundations.cli import main
from rlfoundations.evaluate import load_policy
from rlfoundations.runs import read_json, read_progress
from rlfoundations.settings import ALGORITHM_SETTINGS, PPOSettings, make_settings
from tests.conftest import sigint_default

SUMMARY_KEYS = {"algo", "env", "seed", "episodes", "env_steps", "train_wall_s", "train_cpu_s",
                "solved", "solved_at_env_steps", "solved_at_train_wall_s", "final_eval_mean",
                "final_eval_std"}


def run_cli(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_train_reinforce_cartpole_writes_run_dir(tmp_path, capsys):
    run = tmp_path / "run"
    code, out, _ = run_cli(capsys, "train", "reinforce", "--episodes", "6", "--quiet",
                           "--run-dir", str(run), "--eval-every", "50", "--eval-episodes", "3")
    assert code == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert SUMMARY_KEYS <= summary.keys()
    assert summary["episodes"] == 6 and summary["algo"] == "reinforce"
    assert read_json(run / "summary.json") == summary
    config = read_json(run / "config.json")
    assert config["lr"] == 1e-3 and config["gamma"] == 0.99 and config["seed"] == 0
    assert {"rlfoundations", "torch", "gymnasium"} <= config["versions"].keys()
    episodes = read_progress(run, kind="episode")
    updates = read_progress(run, kind="update")
    assert [r["episode"] for r in episodes] == list(range(1, 7))
    assert sum(r["length"] for r in episodes) == summary["env_steps"]
    assert episodes[-1]["env_steps"] == summary["env_steps"]
    assert len(updates) == 6 and all(math.isfinite(r["loss"]) for r in updates)
    assert all(math.isfinite(r["grad_norm"]) and r["entropy"] > 0 for r in updates)
    assert read_progress(run, kind="eval")
    assert (run / "learning_curve.png").stat().st_size > 1000
    policy, _ = load_policy(run)
    assert policy.n_actions == 2


def test_train_pendulum_uses_gaussian_policy(tmp_path, capsys):
    run = tmp_path / "pend"
    # --preset none: the lesson's settings exactly (exercise 3), not the Pendulum preset
    code, out, _ = run_cli(capsys, "train", "reinforce", "--env", "Pendulum-v1", "--episodes",
                           "2", "--quiet", "--run-dir", str(run), "--eval-episodes", "2",
                           "--preset", "none")
    assert code == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["env_steps"] == 400  # Pendulum episodes are always 200 steps
    assert summary["final_eval_mean"] < 0
    policy, config = load_policy(run)
    assert policy.act_dim == 1 and not policy.discrete
    assert (config["num_envs"], config["lr"], config["gamma"]) == (1, 1e-3, 0.99)
    from rlfoundations.trainer import settings_for

    preset = settings_for("reinforce", env="Pendulum-v1")
    assert (preset.num_envs, preset.episodes_per_update, preset.gamma) == (16, 16, 0.9)


@pytest.mark.parametrize("args, message", [
    (["--lr", "0"], "setting 'lr': input should be greater than 0 (got 0.0)"),
    (["--gamma", "1.5"], "setting 'gamma': input should be less than or equal to 1"),
    (["--lr", "inf"], "setting 'lr': input should be a finite number"),
    (["--episodes-per-update", "3", "--num-envs", "2"], "must be a positive multiple of num_envs"),
    (["--env", "NoSuchEnv-v0"], "unknown environment 'NoSuchEnv-v0'"),
    (["--env", "Taxi-v4"], "observation space Discrete(500) is not supported"),
    (["--policy", "gaussian"], "a gaussian policy does not fit the action space Discrete(2)"),
    (["--env", "Pendulum-v1", "--policy", "categorical"], "categorical policy does not fit"),
])
def test_train_errors_are_one_line(capsys, args, message):
    code, _, err = run_cli(capsys, "train", "reinforce", "--no-save", "--quiet", *args)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("rlf: error:") and message in err


def test_eval_and_gif_and_plot(tmp_path, capsys):
    run = tmp_path / "r"
    assert main(["train", "reinforce", "--episodes", "3", "--quiet", "--run-dir", str(run),
                 "--eval-episodes", "2"]) == 0
    capsys.readouterr()
    code, out, err = run_cli(capsys, "eval", str(run), "--episodes", "3", "--json")
    assert code == 0 and err == ""  # without --gif: the evaluation alone
    assert set(json.loads(out)) == {"env", "episodes", "mean", "std", "min", "max"}
    gif = tmp_path / "ep.gif"
    code, out, err = run_cli(capsys, "eval", str(run), "--episodes", "3", "--gif", str(gif),
                             "--gif-size", "64", "48", "--json")
    assert code == 0
    result = json.loads(out)
    assert result["episodes"] == 3 and result["min"] <= result["mean"] <= result["max"]
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    said = re.fullmatch(r"wrote (.+): (\d+) frames, 64x48, in \d+\.\d s\n", err)
    assert said and said[1] == str(gif), err
    import imageio.v3 as iio

    video = iio.imread(gif, index=None)
    assert video.shape[1:3] == (48, 64) and 1 <= len(video) <= int(said[2])
    png = tmp_path / "curves.png"
    code, out, _ = run_cli(capsys, "plot", str(run), str(run), "-o", str(png), "--window", "2")
    assert code == 0 and png.read_bytes()[:4] == b"\x89PNG"


def test_eval_gif_size_is_checked(tmp_path, capsys):
    code, _, err = run_cli(capsys, "eval", str(tmp_path), "--gif", "x.gif", "--gif-size",
                           "8", "48")
    assert code == 2 and "gif_size" in err and err.count("\n") == 1


def _help(capsys, *args) -> str:
    with pytest.raises(SystemExit) as exc:
        main(["train", *args, "--help"])
    assert exc.value.code in (0, None)
    return capsys.readouterr().out


def _option_default(help_text: str, option: str) -> str:
    """The "(default: ...)" that --help shows for ``option`` (tyro's box, wrapped lines)."""
    flat = " ".join(" ".join(line.strip(" │|").split()) for line in help_text.splitlines())
    start = flat.index(f"{option} ") + len(option)
    nxt = re.search(r" --[a-z]", flat[start:])
    segment = flat[start: start + nxt.start()] if nxt else flat[start:]
    return re.findall(r"\(default: ([^)]*)\)", segment)[-1]


@pytest.mark.parametrize("args, env, source", [
    (("--env", "Hopper-v5"), "Hopper-v5", "the built-in ppo preset for Hopper-v5"),
    ((), "CartPole-v1", "the built-in ppo preset for CartPole-v1"),
    (("--env", "Hopper-v5", "--preset", "none"), None, "the PPOSettings defaults"),
])
def test_train_help_shows_the_values_the_command_runs_with(capsys, args, env, source):
    """``rlf train ppo --env Hopper-v5 --help``: the Hopper preset's values as defaults;
    without --env, those of the default env's (CartPole's) preset; with --preset none, the
    settings class's own."""
    text = _help(capsys, "ppo", *args)
    expected = (make_settings(PPOSettings, env=env) if env else
                make_settings(PPOSettings, env="Hopper-v5", preset="none"))
    assert float(_option_default(text, "--lr")) == expected.lr
    hidden = _option_default(text, "--hidden")
    assert (None if hidden == "None" else tuple(map(int, hidden.split()))) == expected.hidden
    assert int(_option_default(text, "--n-steps")) == expected.n_steps
    assert int(_option_default(text, "--num-envs")) == expected.num_envs
    assert source in " ".join(text.split())
    assert _option_default(text, "--env") == (env or "Hopper-v5")


def test_the_cli_lists_the_registered_algorithms(capsys):
    assert main(["--help"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "rlf train" in x)
    assert line.endswith("rlf train " + "|".join(ALGORITHM_SETTINGS))
    assert main(["train", "--help"]) == 0
    usage = capsys.readouterr().out
    listed = [x.split()[0] for x in usage.split("\n\n", 1)[1].splitlines() if x.strip()]
    assert listed == list(ALGORITHM_SETTINGS)


def test_eval_missing_run_dir(tmp_path, capsys):
    code, _, err = run_cli(capsys, "eval", str(tmp_path / "nope"))
    assert code == 2 and "is not a run directory" in err


def test_sigint_leaves_complete_files(tmp_path):
    run = tmp_path / "interrupted"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-X", "faulthandler", "-m", "rlfoundations", "train", "reinforce",
         "--episodes", "100000", "--run-dir", str(run), "--quiet", "--eval-every", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, preexec_fn=sigint_default)
    deadline = time.time() + 60

    def rows() -> int:  # data rows of progress.csv (the initial checkpoint writes a header)
        path = run / "progress.csv"
        return len(path.read_text().splitlines()) - 1 if path.exists() else 0

    try:
        while rows() < 1 and time.time() < deadline:
            time.sleep(0.2)
        assert rows() >= 1, "no progress written within 60 s"
        proc.send_signal(signal.SIGINT)
        try:  # generous: the run still saves and plots
            out, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)  # faulthandler prints where it is stuck
            _, err = proc.communicate(timeout=30)
            pytest.fail("no exit 120 s after SIGINT; its stacks:\n" + err.decode()[-4000:])
    finally:  # never leave a 100000-episode run behind, whatever failed above
        proc.kill()
    assert proc.returncode == 130, err.decode()
    summary = json.loads(out.decode().strip().splitlines()[-1])
    assert summary["interrupted"] is True and summary["episodes"] > 0
    assert read_json(run / "summary.json") == summary
    with (run / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert sum(r["kind"] == "episode" for r in rows) == summary["episodes"]
    load_policy(run)  # the model file is complete and loads
    assert not [p for p in Path(run).iterdir() if p.name.endswith(".tmp")]


def test_damaged_or_mismatched_model_is_a_clear_error(tmp_path, capsys):
    run = tmp_path / "r"
    assert main(["train", "reinforce", "--episodes", "2", "--quiet", "--run-dir", str(run),
                 "--eval-episodes", "2"]) == 0
    capsys.readouterr()
    config = read_json(run / "config.json")
    (run / "config.json").write_text(json.dumps({**config, "hidden": [32]}))
    code, _, err = run_cli(capsys, "eval", str(run))
    assert code == 2 and "do not match the network that config.json describes" in err
    (run / "config.json").write_text(json.dumps(config))
    (run / "model.safetensors").write_bytes(b"not a model")
    code, _, err = run_cli(capsys, "eval", str(run))
    assert code == 2 and "not a readable safetensors file" in err


def test_run_files_have_the_usual_mode(tmp_path):
    from rlfoundations import train

    train("reinforce", episodes=1, quiet=True, eval_episodes=2, run_dir=str(tmp_path / "m"))
    umask = os.umask(0)
    os.umask(umask)
    for name in ("config.json", "summary.json", "progress.csv", "model.safetensors"):
        assert (tmp_path / "m" / name).stat().st_mode & 0o777 == 0o666 & ~umask


def test_final_evaluation_is_not_repeated(tmp_path):
    from rlfoundations import train

    # 2048 steps of PPO with eval_every 2048: the in-loop evaluation is the final one
    train("ppo", total_timesteps=2048, eval_every=2048, eval_episodes=2, quiet=True,
          num_envs=8, n_steps=256, run_dir=str(tmp_path / "e"))
    evals = read_progress(tmp_path / "e", kind="eval")
    assert len({r["env_steps"] for r in evals}) == len(evals)


def test_mdp_solve_plot(tmp_path, capsys):
    grid, trace = tmp_path / "grid.png", tmp_path / "trace.png"
    assert main(["mdp", "solve", "gridworld", "--plot", str(grid)]) == 0
    assert main(["mdp", "solve", "three-state", "--iterations", "3", "--show-trace",
                 "--plot", str(trace)]) == 0
    assert grid.read_bytes()[:4] == b"\x89PNG" and trace.read_bytes()[:4] == b"\x89PNG"
    assert "plot written to" in capsys.readouterr().err
