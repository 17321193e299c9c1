"""Long runs that survive: checkpoints and resume, divergence
caught, run directories never silently reused, the save order, TensorBoard."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from rlfoundations import train
from rlfoundations.checkpoint import CHECKPOINT_FILE
from rlfoundations.cli import main
from rlfoundations.evaluate import load_policy
from rlfoundations.runs import MODEL_FILE, read_json, read_progress
from rlfoundations.trainer import Trainer, resume, settings_for

LESSON = dict(env="CartPole-v1", episodes=60, eval_every=500, eval_episodes=3, quiet=True,
              checkpoint_every=7, seed=3)


def _without_time(rows):
    """progress.csv rows without wall times, NaN as None (NaN != NaN)."""
    return [{k: None if v != v else v for k, v in r.items() if k != "wall_s"} for r in rows]


class Crash(RuntimeError):
    pass


def test_lessons_reinforce_resumed_after_a_crash_is_the_uninterrupted_run(tmp_path):
    """1 env, 1 episode per update: a run that crashes at update 25 and is resumed from its
    checkpoint (update 21) ends with the same summary and the same progress.csv as a run
    that never stopped (wall times aside)."""
    full = train("reinforce", run_dir=str(tmp_path / "full"), **LESSON)

    trainer = Trainer(settings_for("reinforce", run_dir=str(tmp_path / "cut"), **LESSON))
    real, calls = trainer.agent.update, []

    def update(batch):
        calls.append(1)
        if len(calls) == 25:
            raise Crash("the machine went down")
        return real(batch)

    trainer.agent.update = update
    with pytest.raises(Crash):
        trainer.run()
    cut = tmp_path / "cut"
    assert read_json(cut / "summary.json")["error"].startswith("Crash")  # what was done is kept
    resumed = resume(cut, quiet=True)
    for summary in (full, resumed):
        for key in ("train_wall_s", "train_cpu_s", "solved_at_train_wall_s", "run_dir"):
            summary.pop(key)
    assert resumed == full
    assert (_without_time(read_progress(cut)) == _without_time(read_progress(tmp_path / "full")))
    a = load_policy(cut)[0].state_dict()
    b = load_policy(tmp_path / "full")[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_sigkilled_ppo_run_resumes_to_a_complete_run_directory(tmp_path):
    run = tmp_path / "ppo"
    cmd = [sys.executable, "-m", "rlfoundations", "train", "ppo", "--env", "CartPole-v1",
           "--total-timesteps", "20000", "--run-dir", str(run), "--quiet", "--eval-every", "0",
           "--eval-episodes", "2", "--checkpoint-every", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 90
        while time.time() < deadline:  # wait for a checkpoint past the initial one
            rows = (len((run / "progress.csv").read_text().splitlines())
                    if (run / "progress.csv").exists() else 0)
            if rows > 30:
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    assert not (run / "summary.json").exists()  # killed: no summary yet
    r = subprocess.run([sys.executable, "-m", "rlfoundations", "train", "--resume", str(run),
                        "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["env_steps"] >= 20000 and read_json(run / "summary.json") == summary
    steps = [row["env_steps"] for row in read_progress(run, "update")]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # no row twice
    load_policy(run)


def test_a_diverging_run_stops_with_its_last_good_model(tmp_path, capsys):
    run = tmp_path / "nan"
    code = main(["train", "reinforce", "--env", "Pendulum-v1", "--preset", "none",
                 "--episodes", "100", "--lr", "1000", "--run-dir", str(run), "--quiet",
                 "--eval-episodes", "2"])
    out, err = capsys.readouterr()
    assert code == 3 and "diverged at env step" in err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["diverged"] is True and summary["episodes"] < 100
    assert summary["model_from_env_steps"] < summary["diverged_at_env_steps"]
    policy, _ = load_policy(run)  # loads: the weights are finite
    assert all(torch.isfinite(p).all() for p in policy.parameters())
    rows = read_progress(run, "update")
    assert not np.isfinite(rows[-1]["loss"]) or not np.isfinite(rows[-1]["grad_norm"])
    assert all(np.isfinite(r["loss"]) for r in rows[:-1])


def test_eval_refuses_non_finite_weights(tmp_path, capsys):
    run = tmp_path / "r"
    train("reinforce", episodes=2, run_dir=str(run), quiet=True, eval_episodes=2)
    from safetensors.torch import load_file, save_file

    tensors = load_file(run / MODEL_FILE)
    tensors["policy.net.0.weight"][0, 0] = float("nan")
    save_file(tensors, run / MODEL_FILE)
    assert main(["eval", str(run)]) == 2
    assert "non-finite weights" in capsys.readouterr().err


def test_an_existing_run_directory_is_refused_unless_overwritten(tmp_path, capsys):
    run = tmp_path / "r"
    train("ppo", total_timesteps=512, run_dir=str(run), quiet=True, eval_episodes=2)
    code = main(["train", "reinforce", "--episodes", "3", "--run-dir", str(run), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "already holds a run" in err and "--resume" in err
    assert read_json(run / "config.json")["algo"] == "ppo"  # untouched
    assert main(["train", "reinforce", "--episodes", "3", "--run-dir", str(run), "--quiet",
                 "--overwrite", "--eval-episodes", "2"]) == 0
    assert read_json(run / "config.json")["algo"] == "reinforce"
    assert read_json(run / "summary.json")["episodes"] == 3
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert main(["train", "reinforce", "--run-dir", str(a_file), "--quiet"]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err


def test_a_failed_plot_never_costs_the_summary(tmp_path, monkeypatch, capsys):
    import rlfoundations.plots as plots

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plots, "learning_curve", full_disk)
    summary = train("reinforce", episodes=3, run_dir=str(tmp_path / "r"), quiet=True,
                    eval_episodes=2)
    assert read_json(tmp_path / "r" / "summary.json") == summary
    assert "learning_curve.png not written" in capsys.readouterr().err
    load_policy(tmp_path / "r")


def test_resume_of_a_finished_run_changes_nothing(tmp_path):
    run = tmp_path / "done"
    first = train("reinforce", episodes=4, run_dir=str(run), quiet=True, eval_episodes=2)
    again = resume(run, quiet=True)
    assert again["episodes"] == first["episodes"] == 4
    assert len(read_progress(run, "episode")) == 4
    with pytest.raises(FileNotFoundError, match="no checkpoint to resume from"):
        (run / CHECKPOINT_FILE).unlink() or resume(run)


def test_resume_of_a_run_stopped_when_solved_changes_nothing(tmp_path):
    """A run that stopped at its target (stop_when_solved) is complete: a resume keeps its
    model and log, and does not train on to the next evaluation."""
    run = tmp_path / "solved"
    first = train("reinforce", episodes=200, run_dir=str(run), quiet=True, eval_episodes=2,
                  eval_every=100, target=1.0, stop_when_solved=True)
    assert first["solved"] and first["env_steps"] < 1000
    model = (run / "model.safetensors").read_bytes()
    again = resume(run, quiet=True)
    assert (again["episodes"], again["env_steps"]) == (first["episodes"], first["env_steps"])
    assert len(read_progress(run, "episode")) == first["episodes"]
    assert (run / "model.safetensors").read_bytes() == model


def test_tensorboard_logs_the_usual_keys(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "tb"
    train("ppo", total_timesteps=1024, run_dir=str(run), quiet=True, eval_episodes=2,
          tensorboard=True)
    acc = EventAccumulator(str(run / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("charts/episodic_return", "charts/episodic_length", "losses/value_loss",
                "losses/policy_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
                "losses/explained_variance", "charts/learning_rate", "charts/SPS",
                "eval/mean_return"):
        assert tag in tags, tag
    returns = [e.value for e in acc.Scalars("charts/episodic_return")]
    csv_returns = [r["return"] for r in read_progress(run, "episode")]
    np.testing.assert_allclose(returns, csv_returns, rtol=1e-5)


@pytest.mark.slow  # about 15 s: make test-slow (a sweep's resume stays in test_experiments)
def test_a_sweep_continues_an_unfinished_run_from_its_checkpoint(tmp_path):
    """A job whose folder holds its own run with a checkpoint but no summary (killed) is
    resumed, not started over: the rows already written keep their wall times."""
    from rlfoundations.experiments.sweep import make_jobs, run_jobs

    jobs = make_jobs("reinforce", [{}], range(1), tmp_path,
                     common={"episodes": 6, "eval_episodes": 2, "checkpoint_every": 2})
    run_jobs(jobs, tmp_path, workers=1, progress=False)
    run = tmp_path / "default" / "seed0"
    rows = read_progress(run)
    (run / "summary.json").unlink()  # as if killed after its last checkpoint
    results = run_jobs(jobs, tmp_path, workers=1, progress=False)
    assert results[0]["episodes"] == 6
    def same(rs):  # NaN as None (NaN != NaN); wall times kept
        return [{k: None if v != v else v for k, v in r.items()} for r in rs]

    assert same(read_progress(run)) == same(rows)  # the same rows, wall times too: resumed


def test_ctrl_c_in_the_middle_of_a_batch_keeps_the_last_boundary_checkpoint(tmp_path):
    """A Ctrl-C during an update: the batch was collected but not logged. The checkpoint
    must stay the last one written at a batch boundary, so that a resumed run logs every
    episode once and ends with its budget (a review found the counters out of step)."""
    run = tmp_path / "r"
    s = settings_for("ppo", env="CartPole-v1", total_timesteps=4096, run_dir=str(run),
                     quiet=True, checkpoint_every=1, normalize_obs=True,
                     normalize_reward=True, n_steps=128, num_envs=4, eval_episodes=2)
    trainer = Trainer(s)
    real, calls = trainer.agent.update, []

    def update(batch):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(batch)

    trainer.agent.update = update
    assert trainer.run()["interrupted"] is True
    from rlfoundations import checkpoint

    tensors, state = checkpoint.load(run / CHECKPOINT_FILE)
    assert state["agent"]["env_steps"] == state["run"]["env_steps"]  # in step
    assert len(tensors["returns"]) == state["agent"]["episodes"]
    summary = resume(run, quiet=True)
    episodes = read_progress(run, "episode")
    assert summary["episodes"] == len(episodes)
    assert [r["episode"] for r in episodes] == list(range(1, len(episodes) + 1))
    assert summary["env_steps"] >= 4096


def test_after_divergence_the_model_keeps_the_statistics_it_was_trained_with(tmp_path):
    """The last good checkpoint's weights and its observation statistics go together."""
    from safetensors.torch import load_file

    from rlfoundations import checkpoint

    run = tmp_path / "d"
    s = settings_for("ppo", env="CartPole-v1", total_timesteps=8192, run_dir=str(run),
                     quiet=True, checkpoint_every=2, normalize_obs=True, n_steps=128,
                     num_envs=4, eval_episodes=2)
    trainer = Trainer(s)
    real, calls = trainer.agent.update, []

    def update(batch):
        metrics = real(batch)
        calls.append(1)
        if len(calls) == 5:
            with torch.no_grad():
                next(trainer.agent.policy.parameters()).fill_(float("nan"))
        return metrics

    trainer.agent.update = update
    assert trainer.run()["diverged"] is True
    saved, _ = checkpoint.load(run / CHECKPOINT_FILE)
    model = load_file(run / MODEL_FILE)
    for key in ("obs_norm.mean", "obs_norm.var", "obs_norm.count",
                "policy.net.0.weight"):
        assert torch.equal(model[key], saved[key]), key


def test_a_damaged_checkpoint_is_one_line(tmp_path, capsys):
    run = tmp_path / "r"
    train("reinforce", episodes=2, run_dir=str(run), quiet=True, eval_episodes=2)
    (run / CHECKPOINT_FILE).write_bytes(b"\x00garbage")
    assert main(["train", "--resume", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a readable checkpoint" in err


# ------------------------------------------------------------ faults during the save
def _main_thread_only():
    import threading

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers run in the main thread only")


def test_three_ctrl_c_50_ms_apart_exit_130_with_every_file_whole(tmp_path):
    """The first stops the training, the others land in the save, the plot or the exit:
    all are held, so the run is whole, exit 130 (a third one used to kill the process by
    the signal, exit -2), and the last message names only files that are there."""
    from tests.conftest import sigint_default

    run = tmp_path / "r"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rlfoundations", "train", "reinforce", "--episodes", "100000",
         "--eval-every", "0", "--eval-episodes", "2", "--run-dir", str(run), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    try:
        deadline = time.time() + 60
        while not (run / "progress.csv").is_file() and time.time() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)  # into the training
        for _ in range(3):
            proc.send_signal(signal.SIGINT)
            time.sleep(0.05)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["interrupted"] is True and read_json(run / "summary.json") == summary
    assert "not written ()" not in err and "Traceback" not in err
    listed = err.strip().splitlines()[-1].rsplit("(", 1)[1].rstrip(")").split(", ")
    assert "summary.json" in listed and all((run / name).is_file() for name in listed)
    load_policy(run)
    assert len(read_progress(run, "episode")) == summary["episodes"]


def test_a_ctrl_c_in_the_plot_is_named_and_exits_130(tmp_path, monkeypatch, capsys):
    _main_thread_only()
    import rlfoundations.plots as plots

    def plot(*args, **kwargs):  # the Ctrl-C arrives while the plot is drawn
        signal.raise_signal(signal.SIGINT)
        time.sleep(1.0)  # (the handler raises before this ends)
        raise AssertionError("the Ctrl-C did not stop the plot")

    monkeypatch.setattr(plots, "learning_curve", plot)
    run = tmp_path / "r"
    assert main(["train", "reinforce", "--episodes", "3", "--eval-episodes", "2", "--quiet",
                 "--run-dir", str(run)]) == 130
    out, err = capsys.readouterr()
    assert "rlf: warning: learning_curve.png not written (interrupted)" in err
    assert "learning_curve.png" not in err.strip().splitlines()[-1]  # not listed as written
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["interrupted"] is True and read_json(run / "summary.json") == summary


def test_a_ctrl_c_inside_the_save_leaves_whole_files_that_resume(tmp_path, monkeypatch):
    """A first Ctrl-C stops the training; then one lands inside every write of the save
    (between a file's write and its rename): held, the files all parse, and the run
    resumes to its budget with every episode logged once."""
    _main_thread_only()
    import os

    from rlfoundations import checkpoint

    run = tmp_path / "r"
    s = settings_for("reinforce", env="CartPole-v1", episodes=12, eval_every=0,
                     eval_episodes=2, quiet=True, run_dir=str(run), checkpoint_every=2)
    trainer = Trainer(s)
    real_update, real_fsync, saving, hits = trainer.agent.update, os.fsync, [], []

    def update(batch):
        if trainer.state.updates == 5:
            saving.append(1)
            signal.raise_signal(signal.SIGINT)  # the first: stops the training
        return real_update(batch)

    def fsync(fd):
        if saving:
            hits.append(1)
            signal.raise_signal(signal.SIGINT)  # inside atomic_write, before its rename
        return real_fsync(fd)

    trainer.agent.update = update
    monkeypatch.setattr(os, "fsync", fsync)
    summary = trainer.run()
    monkeypatch.undo()
    assert len(hits) >= 4  # summary, log, model, checkpoint, summary again
    assert summary["interrupted"] is True and read_json(run / "summary.json") == summary
    assert not any(p.name.endswith(".tmp") for p in run.iterdir())
    load_policy(run)
    checkpoint.load(run / CHECKPOINT_FILE)  # (the last one at a batch boundary: see above)
    done = resume(run, quiet=True)
    episodes = read_progress(run, "episode")
    assert done["episodes"] == 12 and "interrupted" not in done
    assert [r["episode"] for r in episodes] == list(range(1, 13))


def test_a_full_disk_at_the_last_checkpoint_keeps_a_summary_and_names_the_file(
        tmp_path, monkeypatch, capsys):
    """The disk fills up with the model: the message names the checkpoint, and
    summary.json (written first) is there with the run's figures, marked "saving", so a
    sweep reruns the run; once there is space, a resume completes it."""
    import errno
    import os
    import tempfile

    real_mkstemp, real_fsync, full, temps = tempfile.mkstemp, os.fsync, [], {}

    def mkstemp(*args, **kwargs):
        fd, path = real_mkstemp(*args, **kwargs)
        temps[fd] = Path(path).name
        return fd, path

    def fsync(fd):  # as write() on a full disk: ENOSPC, and no file named
        name = temps.get(fd, "")
        if full and name.startswith(f".{CHECKPOINT_FILE}."):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if name.startswith(f".{MODEL_FILE}."):
            full.append(1)  # the model fits; the checkpoint after it does not
        return real_fsync(fd)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "fsync", fsync)
    run = tmp_path / "r"
    code = main(["train", "reinforce", "--episodes", "3", "--eval-episodes", "2", "--quiet",
                 "--run-dir", str(run)])
    err = capsys.readouterr().err
    monkeypatch.undo()
    assert code == 2 and err.count("\n") == 1
    assert f"No space left on device ({run / CHECKPOINT_FILE})" in err
    summary = read_json(run / "summary.json")
    assert summary["saving"] is True and summary["episodes"] == 3
    load_policy(run)
    from rlfoundations.experiments.sweep import Job, _done

    job = Job("reinforce", {"episodes": 3, "eval_episodes": 2}, "default", 0, str(run))
    config = read_json(run / "config.json")
    monkeypatch.setattr(job, "as_kwargs", lambda: {k: config[k] for k in (
        "episodes", "eval_episodes", "seed")})
    assert _done(job) is None  # not a finished run: a sweep runs it again
    done = resume(run, quiet=True)
    assert "saving" not in done and read_json(run / "summary.json") == done
