"""rlf tune: bad input is one line; the pruner stops a run at the evaluation it says so; a
tune killed with SIGKILL continues the same study, repeats no finished trial and reruns the
one it lost; the best trial is a preset rlf train accepts; on a real Ray cluster."""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from rlfoundations.cli import main  # noqa: E402
from rlfoundations.experiments.tune import (  # noqa: E402
    STUDY_NAME,
    Reporter,
    TuneSettings,
    load_space,
    tune,
)

try:  # a real local Ray cluster, as the sweep's test starts one
    from tests.test_ray_cluster import cluster  # noqa: F401
except pytest.skip.Exception:  # no Ray
    cluster = None

ROOT = Path(__file__).resolve().parents[1]


def _one_line(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_bad_input_is_one_line_and_starts_nothing(tmp_path, capsys):
    space = tmp_path / "space.json"
    space.write_text(json.dumps({"lr": {"low": 1e-4, "high": 1e-2}, "learning_rat": {
        "choices": [1, 2]}}))
    out = tmp_path / "t"
    err = _one_line(capsys, ["tune", "ppo", "--space", str(space), "--out", str(out)])
    assert "unknown parameter 'learning_rat'" in err and "lr" in err
    space.write_text(json.dumps({"n_epochs": {"choices": [5, 0]}}))
    assert "n_epochs" in _one_line(capsys, ["tune", "ppo", "--space", str(space), "--out",
                                            str(out)])
    space.write_text(json.dumps({"seed": {"choices": [1, 2]}}))
    assert "set by the tuner" in _one_line(capsys, ["tune", "ppo", "--space", str(space)])
    err = _one_line(capsys, ["tune", "ppo", "--budget", "1000", "--eval-every", "4096",
                             "--out", str(out)])
    assert "--budget 1000 is too small" in err
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    err = _one_line(capsys, ["tune", "ppo", "--backend", "ray", "--ray-address",
                             f"127.0.0.1:{port}", "--out", str(out)])
    assert "no Ray cluster" in err
    assert not out.exists()  # nothing was started or written


def test_a_trial_is_the_envs_preset_with_sampled_values(tmp_path):
    """A trial's jobs: the env, its preset under the sampled values, the tune's budget and
    evaluations, one run directory per seed; every built-in space is valid."""
    from rlfoundations.experiments.tune import Tuner
    from rlfoundations.settings import builtin_presets
    from rlfoundations.trainer import settings_for

    for algo in ("reinforce", "a2c", "ppo"):
        assert load_space(algo, None)
    tuner = Tuner(TuneSettings(algo="ppo", env="Pendulum-v1", trials=2, budget=20_000,
                               seeds=2, out=str(tmp_path / "t")))
    jobs = tuner.more()
    assert [j.seed for j in jobs] == [0, 1] and jobs[1].run_dir.endswith("trial0000/seed1")
    # a local tune's study file: WAL (commits without waiting for the disk)
    with sqlite3.connect(tmp_path / "t" / "study.db") as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    settings = settings_for("ppo", **jobs[0].as_kwargs())
    assert settings.env == "Pendulum-v1" and settings.total_timesteps == 20_000
    assert settings.eval_every == 2_000
    assert settings.reward_scale == builtin_presets("ppo")["Pendulum-v1"]["reward_scale"]
    space = load_space("ppo", None)
    assert settings.n_epochs in space["n_epochs"]["choices"]
    assert space["lr"]["low"] <= settings.lr <= space["lr"]["high"]
    assert settings.batch_size <= settings.n_steps * settings.num_envs
    # a range of whole numbers is an integer range only for a setting that is an integer
    from rlfoundations.experiments.tune import check_space

    ranges = check_space("ppo", {"n_steps": {"low": 32, "high": 256, "log": True},
                                 "vf_coef": {"low": 0, "high": 1}}, "s")
    assert ranges["n_steps"]["int"] and not ranges["vf_coef"]["int"]


def test_the_pruner_stops_the_run_at_that_evaluation(tmp_path):
    """Five finished trials whose evaluations were all 500: a run evaluating far below their
    median is pruned at its first evaluation after the warm-up, and stops training there."""
    from rlfoundations.experiments.tune import _storage, _url
    from rlfoundations.trainer import Trainer, settings_for

    db = tmp_path / "study.db"
    study = optuna.create_study(study_name=STUDY_NAME, storage=_storage(_url(db)),
                                direction="maximize")  # the reporter's, opened once
    for _ in range(5):
        study.add_trial(optuna.trial.create_trial(
            value=500.0, intermediate_values={k: 500.0 for k in range(1, 9)}))
    trial = study.ask()
    reporter = Reporter(str(db), trial._trial_id, "median", evaluations=8, eval_every=256,
                        seed=0, watch=True)
    trainer = Trainer(settings_for("ppo", env="CartPole-v1", total_timesteps=2048,
                                   num_envs=2, n_steps=64, batch_size=64, n_epochs=1,
                                   eval_every=256, eval_episodes=1, quiet=True,
                                   run_dir=str(tmp_path / "run")))
    trainer.on_eval = reporter
    with pytest.raises(optuna.TrialPruned):
        trainer.run()
    # the median pruner waits a third of the evaluations (steps 0, 1): pruned at step 2
    assert reporter.last_step == 2
    assert trainer.state.env_steps < 2048
    assert sorted(study.trials[-1].intermediate_values) == [1, 2]
    # the trial's other seeds: on while it runs, stopped once it is told pruned
    other = Reporter(str(db), trial._trial_id, "median", evaluations=8, eval_every=256,
                     seed=1, watch=False)
    other(256, 0.0)
    study.tell(trial, state=optuna.trial.TrialState.PRUNED)
    with pytest.raises(optuna.TrialPruned):
        other(512, 0.0)


def test_a_worker_loads_the_study_once_and_sees_the_trials_told_since(tmp_path):
    """The reporters of one worker's trials share one loaded study (Optuna's cache of the
    finished trials lives as long as the worker), and it still sees the trials finished
    after it was loaded: the fifth complete trial lets the median pruner start."""
    from rlfoundations.experiments.tune import _storage, _url

    db = tmp_path / "study.db"
    study = optuna.create_study(study_name=STUDY_NAME, storage=_storage(_url(db)),
                                direction="maximize")

    def finished():
        study.add_trial(optuna.trial.create_trial(
            value=500.0, intermediate_values={k: 500.0 for k in range(1, 9)}))

    def reporter(trial):
        return Reporter(str(db), trial._trial_id, "median", evaluations=8, eval_every=256,
                        seed=0, watch=True)

    for _ in range(4):
        finished()
    first = reporter(study.ask())
    first(256, 0.0)
    first(512, 0.0)  # past the warm-up, but 4 complete trials: not pruned
    finished()
    second = reporter(study.ask())
    second(256, 0.0)
    with pytest.raises(optuna.TrialPruned):
        second(512, 0.0)
    assert second._trial.study is first._trial.study


def _rlf(args: list[str], cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    return subprocess.Popen([sys.executable, "-m", "rlfoundations", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _rows(out: Path) -> list[dict]:
    try:
        with (out / "trials.csv").open() as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


TUNE = ["tune", "ppo", "--env", "CartPole-v1", "--trials", "2", "--budget", "2048",
        "--eval-every", "512", "--last", "2", "--eval-episodes", "1", "--workers", "1",
        "--pruner", "none", "--set", "num_envs=2", "--set", "n_steps=64", "--set",
        "batch_size=64", "--set", "n_epochs=1", "--quiet", "--out", "t"]


@pytest.mark.slow  # about 12 s: make test-slow
def test_a_killed_tune_resumes_with_no_lost_and_no_repeated_trial(tmp_path, capsys):
    (tmp_path / "space.json").write_text(json.dumps({"lr": {"low": 1e-4, "high": 1e-2,
                                                            "log": True}}))
    args = [*TUNE, "--space", "space.json"]
    out = tmp_path / "t"
    first = _rlf(args, tmp_path)
    try:  # killed while the second trial trains, the first one finished
        end = time.monotonic() + 120
        while not ([r for r in _rows(out) if r["state"] == "complete"]
                   and (out / "trial0001" / "seed0" / "progress.csv").is_file()):
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < end, "the first trial did not finish"
            time.sleep(0.05)
        first.send_signal(signal.SIGKILL)
    finally:
        first.wait(30)
    done = out / "trial0000" / "seed0" / "summary.json"
    stamp = done.stat().st_mtime_ns
    # the same command again (in this process: the CLI's own start is the killed one's)
    cwd = Path.cwd()
    os.chdir(tmp_path)
    try:
        assert main(args) == 0
    finally:
        os.chdir(cwd)
    assert done.stat().st_mtime_ns == stamp  # the finished trial was not run again
    study = optuna.load_study(study_name=STUDY_NAME, storage=f"sqlite:///{out / 'study.db'}")
    states = [t.state.name for t in study.trials]
    assert states == ["COMPLETE", "FAIL", "COMPLETE"]
    lost = study.trials[1]
    assert lost.user_attrs["interrupted"]
    rerun = [t for t in study.trials if t.user_attrs.get("rerun_of") == 1]
    assert len(rerun) == 1 and rerun[0].params == lost.params  # trained again, same settings
    rows = _rows(out)
    assert [r["state"] for r in rows] == ["complete", "interrupted", "complete"]
    # the best trial is a preset that rlf train takes
    from rlfoundations.trainer import settings_for

    best = json.loads((out / "best.json").read_text())
    best_trial = max((t for t in study.trials if t.value is not None), key=lambda t: t.value)
    assert best["lr"] == best_trial.params["lr"] and best["total_timesteps"] == 2048
    settings = settings_for("ppo", env="CartPole-v1", preset=str(out / "best.json"))
    assert settings.lr == best["lr"] and settings.n_steps == 64
    assert (out / "history.png").stat().st_size > 0
    summary = json.loads((out / "tune.json").read_text())
    assert summary["recovered"] == 1 and summary["best_trial"] == best_trial.number
    assert f"best: trial {best_trial.number}" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.skipif(cluster is None, reason="needs Ray")
def test_tune_on_a_ray_cluster(cluster, tmp_path):  # noqa: F811
    """Against a real local Ray cluster started from another folder: every trial's run
    lands under the driver's --out."""
    head, address, _ = cluster
    driver = tmp_path / "B"
    driver.mkdir()
    s = TuneSettings(algo="ppo", env="CartPole-v1", trials=2, budget=1024, eval_every=512,
                     last=1, eval_episodes=2, pruner="none", workers=2, backend="ray",
                     ray_address=address, out=str(driver / "t"),
                     set={"num_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1})
    summary = tune(s)
    assert summary["states"] == {"complete": 2}, (driver / "t" / "trials.csv").read_text()
    runs = sorted((driver / "t").rglob("summary.json"))
    assert len(runs) == 2 and not list(head.rglob("summary.json"))
    assert (driver / "t" / "best.json").is_file()
