"""Faults a hostile but fair user finds, each a test (docs/reliability.md lists them).

The faulty envs live in tests/faulty_envs.py, registered on import, so spawned workers find
them by id ("tests.faulty_envs:Raising-v0")."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rlfoundations.cli import main
from rlfoundations.experiments.sweep import Job, check_ray_address, grid, make_jobs, run_jobs
from rlfoundations.runs import read_progress
from tests.conftest import sigint_default

ROOT = Path(__file__).resolve().parents[1]
RLF = [sys.executable, "-m", "rlfoundations"]
TINY = ["--set", "eval_every=0", "--set", "eval_episodes=2"]
RAISING = "tests.faulty_envs:Raising-v0"


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _one_line(err: str) -> str:
    lines = [x for x in err.strip().splitlines() if x.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("rlf: error: ") and "Traceback" not in err
    return lines[0]


# ------------------------------------------------------------ 3. sweeps outlive trials
@pytest.mark.parametrize("workers", [pytest.param("1", marks=pytest.mark.slow), "2"])
def test_failing_trial_is_recorded_and_the_others_reported(tmp_path, capsys, workers):
    out = tmp_path / "sw"
    argv = ["sweep", "reinforce", "--grid", f"env=CartPole-v1,{RAISING}", "--set",
            "episodes=40", *TINY, "--seeds", "1", "--workers", workers, "--out", str(out)]
    assert main(argv) == 1  # finished, with a failed trial
    text = capsys.readouterr().out
    assert "RuntimeError: the simulator lost its state after 300 steps" in text
    assert "CartPole" in text and "1 job(s) did not finish" in text
    saved = json.loads((out / "sweep.json").read_text())
    status = {r["label"]: r["status"] for r in saved["results"]}
    assert status == {"env=CartPole-v1": "ok", f"env={RAISING}": "failed"}
    assert saved["finished"] == 1 and saved["failed"] == 1
    bad = out / f"env={RAISING}" / "seed0"
    assert "the simulator lost its state" in (bad / "traceback.txt").read_text()
    good = out / "env=CartPole-v1" / "seed0" / "summary.json"
    stamp = good.stat().st_mtime_ns
    assert main(argv) == 1  # a rerun retries only the failed job
    assert good.stat().st_mtime_ns == stamp
    assert "Traceback" in (bad / "traceback.txt").read_text()


def test_a_worker_that_dies_is_retried_then_recorded(tmp_path, monkeypatch):
    """Retried up to MAX_TRIES runs (3), then recorded; here 2 runs, a worker start less."""
    from rlfoundations.experiments import sweep

    assert sweep.MAX_TRIES == 3  # docs/reliability.md: "after 3 deaths"
    monkeypatch.setattr(sweep, "MAX_TRIES", 2)
    jobs = make_jobs("reinforce", grid({"env": ["CartPole-v1",
                                                "tests.faulty_envs:Crashing-v0"]}),
                     range(1), tmp_path, common={"episodes": 10, "eval_every": 0,
                                                 "eval_episodes": 2})
    results = run_jobs(jobs, tmp_path, workers=2, progress=False)
    assert [r["status"] for r in results] == ["ok", "failed"]
    assert "died 2 times" in results[1]["error"] and "exit code 17" in results[1]["error"]


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(x) for x in (task / "children").read_text().split()]
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")


def _long_sweep(out: Path, seeds: int = 4) -> subprocess.Popen:
    return subprocess.Popen(
        [*RLF, "sweep", "reinforce", "--set", "episodes=100000", *TINY, "--seeds", str(seeds),
         "--workers", "2", "--out", str(out)], env=_env(), cwd=out.parent,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=sigint_default)


def _wait_for(cond, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.2)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("to_group", [False, pytest.param(True, marks=pytest.mark.slow)],
                         ids=["parent", "terminal"])
def test_ctrl_c_starts_nothing_new_and_running_jobs_save(tmp_path, to_group):
    out = tmp_path / "sw"
    proc = _long_sweep(out)
    runs = [out / "default" / f"seed{i}" for i in range(4)]
    _wait_for(lambda: all((r / "progress.csv").is_file() for r in runs[:2]))
    if to_group:  # a terminal's Ctrl-C reaches the whole process group
        os.killpg(proc.pid, signal.SIGINT)
    else:
        os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    for r in runs[:2]:
        summary = json.loads((r / "summary.json").read_text())
        assert summary["interrupted"] and (r / "model.safetensors").is_file()
    assert not runs[2].exists() and not runs[3].exists()  # queued jobs never started
    assert json.loads((out / "sweep.json").read_text())["finished"] == 0


def _same(a: list[dict], b: list[dict]) -> bool:
    """Rows equal, NaN as None (NaN != NaN)."""
    def clean(rows):
        return [{k: None if v != v else v for k, v in r.items()} for r in rows]
    return clean(a) == clean(b)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_end_when_the_parent_is_killed_and_a_rerun_resumes(tmp_path):
    """SIGKILL of the sweep's parent: its workers end too (each saves what it did), and
    the same sweep run again continues each run from its checkpoint to its budget, every
    episode logged once."""
    out = tmp_path / "sw"
    episodes = 150
    argv = ["sweep", "reinforce", "--set", f"episodes={episodes}", *TINY, "--set",
            "checkpoint_every=5", "--seeds", "2", "--workers", "2", "--out", str(out)]
    proc = subprocess.Popen([*RLF, *argv], env=_env(), cwd=out.parent,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=sigint_default)
    runs = [out / "default" / f"seed{i}" for i in range(2)]
    _wait_for(lambda: all((r / "progress.csv").is_file() for r in runs))
    workers = [k for k in _children(proc.pid) if _alive(k)]
    assert len(workers) >= 2
    proc.kill()
    proc.communicate(timeout=30)  # stdout closes: no worker holds it open
    _wait_for(lambda: not any(_alive(w) for w in workers), timeout=30)
    for run in runs:  # SIGTERM from the parent's death: each saved what it did
        assert json.loads((run / "summary.json").read_text())["interrupted"]
    from rlfoundations import checkpoint

    kept = []  # the rows each checkpoint covers: a resumed run keeps them as they are
    for run in runs:
        rows = checkpoint.load(run / "checkpoint.safetensors")[1]["progress_rows"]
        kept.append(read_progress(run)[:rows])
        assert rows and len(read_progress(run, "episode")) < episodes  # killed mid-run
    again = subprocess.run([*RLF, *argv], env=_env(), cwd=out.parent, capture_output=True,
                           text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    for run, rows in zip(runs, kept, strict=True):
        assert _same(read_progress(run)[:len(rows)], rows)  # wall times too: resumed
        summary = json.loads((run / "summary.json").read_text())
        assert summary["episodes"] == episodes and "interrupted" not in summary
        logged = [r["episode"] for r in read_progress(run, "episode")]
        assert logged == list(range(1, episodes + 1))  # resumed: none twice, none lost
        updates = [r["update"] for r in read_progress(run, "update")]
        assert updates == list(range(1, len(updates) + 1))


def test_a_full_disk_under_a_sweep_is_one_line(tmp_path, monkeypatch, capfd):
    """sweep.json cannot be written after the first job: one line naming it, exit 2, at
    once (it used to be taken for the worker's death: the job was run three times, and the
    worker, stopped while it exited, printed KeyboardInterrupt from an atexit callback).
    capfd: the worker's own stderr is seen too."""
    import tempfile

    real_mkstemp, real_fsync, temps = tempfile.mkstemp, os.fsync, {}

    def mkstemp(*args, **kwargs):
        fd, path = real_mkstemp(*args, **kwargs)
        temps[fd] = Path(path).name
        return fd, path

    def fsync(fd):  # in this process only: the sweep's worker writes as usual
        if temps.get(fd, "").startswith(".sweep.json."):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write(): no file
        return real_fsync(fd)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "fsync", fsync)
    out = tmp_path / "sw"
    code = main(["sweep", "reinforce", "--set", "episodes=2", *TINY, "--seeds", "2",
                 "--workers", "1", "--out", str(out)])
    err = capfd.readouterr().err
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("runs ")]
    assert code == 2 and lines == [
        f"rlf: error: No space left on device ({out / 'sweep.json'})"], err
    assert (out / "default" / "seed0" / "summary.json").is_file()  # run once, not retried
    assert not (out / "default" / "seed1").exists()


def test_what_a_trial_prints_is_kept_in_its_result(tmp_path, monkeypatch, capsys):
    """A trial's plot on a full disk: its warning goes to the result (sweep.json), not
    among the sweep's own lines."""
    import rlfoundations.plots as plots
    from rlfoundations.experiments.sweep import _run_job

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "learning_curve.png")

    monkeypatch.setattr(plots, "learning_curve", full_disk)
    job = Job("reinforce", {"episodes": 2, "eval_episodes": 2}, "default", 0,
              str(tmp_path / "r"))
    result = _run_job(job)
    assert result["status"] == "ok" and capsys.readouterr().err == ""
    assert result["warnings"] == [
        "rlf: warning: learning_curve.png not written ([Errno 28] No space left on device: "
        "'learning_curve.png')"]


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIGKILL, waitpid")
def test_a_worker_that_dies_between_two_jobs_hands_its_job_on(tmp_path):
    """A worker killed after it sent a result and before it gets the next job: the job goes
    to a new worker (the send to the dead one used to end the sweep with BrokenPipeError).
    The test reaps the dead worker itself, so the pool still takes it for alive, as it
    does when the death falls between its look and its send."""
    from rlfoundations.experiments import sweep

    jobs = make_jobs("reinforce", [{}], range(2), tmp_path,
                     common={"episodes": 2, "eval_every": 0, "eval_episodes": 2})
    results: dict[int, dict] = {}

    def record(i: int, result: dict) -> None:
        results[i] = result
        if len(results) == 1:  # its worker is idle now
            pid = pool.pool[0].proc.pid
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)

    class Bar:
        def advance(self) -> None:
            pass

    pool = sweep._LocalPool(jobs, [0, 1], 1, record, Bar())
    try:
        pool.run()
    finally:
        pool.close()
    assert [results[i]["status"] for i in (0, 1)] == ["ok", "ok"]


@pytest.mark.parametrize("argv, message", [
    (["--grid", "lr=0.001,1e-3"], "--grid lr: 0.001 and 1e-3 are the same value"),
    (["--grid", "lr=0.001", "--grid", "lr=0.002"], "--grid lr is given twice"),
    (["--set", "seed=5"], "setting 'seed' cannot be swept or set"),
    (["--grid", "seed=1,2"], "setting 'seed' cannot be swept or set"),
    (["--grid", "episodes=5", "--set", "episodes=10"],
     "setting 'episodes' is both a --grid axis and a --set value"),
    (["--grid", "env=a/b,a_b"], "would write the same run directory"),
])
def test_sweep_grid_mistakes_are_named(tmp_path, capsys, argv, message):
    assert main(["sweep", "reinforce", *argv, "--out", str(tmp_path / "sw")]) == 2
    assert message in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "sw").exists()


def test_a_diverged_run_is_a_finished_result(tmp_path):
    job = Job("reinforce", {"episodes": 2}, "default", 0, str(tmp_path / "r"))
    run = Path(job.run_dir)
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": "reinforce", "episodes": 2,
                                                 "seed": 0}))
    (run / "summary.json").write_text(json.dumps({"episodes": 2, "diverged": True}))
    from rlfoundations.experiments.sweep import _done

    assert _done(job)["status"] == "diverged"


# ------------------------------------------------------------------- 4. Ray (fast part)
def test_ray_address_nobody_listens_on_fails_fast(capsys):
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="no Ray cluster at 127.0.0.1:1"):
        check_ray_address("127.0.0.1:1")
    assert main(["sweep", "reinforce", "--backend", "ray", "--ray-address", "127.0.0.1:1",
                 "--out", "/nonexistent-never-made"]) == 2
    assert "no Ray cluster at 127.0.0.1:1" in _one_line(capsys.readouterr().err)
    assert time.monotonic() - t0 < 15


# ------------------------------------------------------------ 5. every OS error is one line
def _raise(err: int):
    def f(*args, **kwargs):
        raise OSError(err, os.strerror(err), str(args[0]) if args else None)
    return f


@pytest.mark.parametrize("err", [errno.EROFS, errno.ENOSPC])
@pytest.mark.parametrize("argv", [
    ["train", "reinforce", "--episodes", "2", "--eval-episodes", "2"],
    ["mdp", "solve", "three-state", "--plot", "{tmp}/v.png"],
    ["sweep", "reinforce", "--set", "episodes=2", *TINY, "--seeds", "1", "--workers", "1",
     "--out", "{tmp}/sw"],
], ids=["train", "mdp-plot", "sweep"])
def test_read_only_and_full_disk_are_one_line(tmp_path, monkeypatch, capsys, err, argv):
    import tempfile

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tempfile, "mkstemp", _raise(err))  # every atomic write
    monkeypatch.setattr(Path, "mkdir", _raise(err))
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    assert os.strerror(err) in _one_line(capsys.readouterr().err)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc")
def test_a_real_unwritable_place_is_one_line(capsys):
    assert main(["train", "reinforce", "--episodes", "2", "--run-dir", "/proc/rlf/run"]) == 2
    assert "(/proc/rlf" in _one_line(capsys.readouterr().err)


def test_run_dir_or_out_naming_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["train", "reinforce", "--episodes", "2", "--run-dir", str(f)]) == 2
    assert str(f) in _one_line(capsys.readouterr().err)
    assert main(["sweep", "reinforce", "--out", str(f)]) == 2
    assert f"--out {f} is a file" in _one_line(capsys.readouterr().err)
    assert f.read_text() == "x"


@pytest.mark.parametrize("content, message", [
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b'{"gamma": 0.9, "states": 1000000000, "actions": 2, "transitions": [[0, 0, 0, 1]]}',
     "2,000,000,000 state-action pairs is more than this reads"),
    (b'{"gamma": 0.9, "name": "\xff\xfe"}', "not UTF-8 text"),
    (b'{"gamma": 0.9, "states": 2, "actions": 1, "P": [[[1, 0], [0, 1]]], "R": [[0], [0]],'
     b' "grid": [true, true]}', "'grid': expected [rows, cols], two positive integers"),
])
def test_hostile_mdp_files_are_one_line(tmp_path, capsys, content, message):
    path = tmp_path / "m.json"
    path.write_bytes(content)
    assert main(["mdp", "solve", str(path)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert message in line and str(path) in line


def test_non_utf8_preset_names_the_file(tmp_path, capsys):
    path = tmp_path / "p.json"
    path.write_bytes(b'{"lr": "\xff"}')
    assert main(["train", "reinforce", "--preset", str(path)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(path) in line and "not UTF-8" in line


@pytest.mark.parametrize("env", ["Blackjack-v1", "tests.faulty_envs:DictObs-v0"])
def test_unsupported_spaces_are_named(capsys, env):
    assert main(["train", "reinforce", "--env", env, "--no-save"]) == 2
    line = _one_line(capsys.readouterr().err.splitlines()[-1])
    assert "is not supported" in line and "observation space" in line


@pytest.mark.parametrize("seed", ["-1", "99999999999999999999"])
@pytest.mark.parametrize("cmd", [["train", "reinforce"], ["experiment", "gradient-variance"],
                                 ["experiment", "variance"]])
def test_bad_seeds_name_the_setting(capsys, cmd, seed):
    argv = [*cmd, f"--seed={seed}"] if cmd[0] == "train" or cmd[1] != "variance" else [
        *cmd, f"--seeds={seed}"]
    assert main(argv) == 2
    assert "seed" in _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("argv, message", [
    (["mdp", "solve", "gridworld", "--tol", "abc"],
     "Error parsing --tol: could not convert string to float: 'abc'"),
    (["mdp", "solve", "gridworld", "--methd", "x"], "perhaps you meant --method"),
    (["mdp", "solve"], "Missing from rlf mdp solve: NAME|FILE"),
    (["sweep", "ppo", "--workers", "x"], "Error parsing --workers"),
    (["train", "ppo", "--lr", "fast"], "Error parsing --lr"),
    (["experiment", "variance", "--backend", "slurm"], "--backend"),
])
def test_tyro_parse_errors_are_one_line(capsys, argv, message):
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert message in line and "--help)" in line


def test_help_stays_whole(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["mdp", "solve", "--help"])
    assert exc.value.code == 0
    assert len(capsys.readouterr().out.splitlines()) > 10


def test_mdp_solve_iterations_zero(capsys):
    assert main(["mdp", "solve", "gridworld", "--iterations", "0"]) == 0
    text = capsys.readouterr().out
    assert "gamma = 1" not in text and "gamma=0.9" in text
    assert main(["mdp", "solve", "three-state", "--method", "policy-iteration",
                 "--iterations", "0", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["iterations"] == 0
    from rlfoundations.mdp import examples, uniform_policy

    mdp = examples.make("three-state")
    assert doc["policy"] == uniform_policy(mdp.q_mask).tolist()  # no improvement made


def test_closed_stdout_is_not_an_error(tmp_path):
    n = 30_000  # a --json of V for 30k states: far more than a pipe holds
    doc = {"gamma": 0.5, "states": n, "actions": 1,
           "transitions": [[s, 0, s, 1.0, 1.0] for s in range(n)]}
    (tmp_path / "big.json").write_text(json.dumps(doc))
    proc = subprocess.Popen([*RLF, "mdp", "solve", str(tmp_path / "big.json"), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.read(10)
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(60) == 0 and err == b""


def test_variance_checks_the_budget_before_training(tmp_path, capsys):
    assert main(["experiment", "variance", "--env", "Pendulum-v1", "--episodes", "20",
                 "--last", "5", "--out", str(tmp_path / "v")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "episodes (20) must be a multiple of episodes_per_update (16" in line
    assert not (tmp_path / "v" / "runs").exists()


def test_env_that_raises_keeps_what_was_done(tmp_path):
    from rlfoundations.trainer import train

    with pytest.raises(RuntimeError):
        train("reinforce", env=RAISING, episodes=100, eval_every=0, eval_episodes=2,
              run_dir=str(tmp_path / "r"), quiet=True)
    from rlfoundations.runs import read_progress

    # 30 episodes of 10 steps were done before the fault at step 301
    assert len(read_progress(tmp_path / "r", kind="episode")) == 30
    from rlfoundations.evaluate import load_policy
    from rlfoundations.runs import read_json

    assert read_json(tmp_path / "r" / "summary.json")["error"].startswith("RuntimeError")
    # the model of what was learned (its env's module allowed: a run of our own), and a
    # checkpoint to resume
    load_policy(tmp_path / "r", allow_import=["tests.faulty_envs"])
    assert (tmp_path / "r" / "checkpoint.safetensors").is_file()


_SIGNAL_ON_A_THREAD = """
import signal, sys, threading, time
from pathlib import Path
from rlfoundations.experiments.sweep import make_jobs, run_jobs

out = Path(sys.argv[1])
jobs = make_jobs("reinforce", [{}], range(2), out,
                 common={"episodes": 100000, "eval_every": 0, "eval_episodes": 2})

def fire():  # the kernel may hand a process's SIGINT to any of its threads: here, this one
    runs = [out / "default" / f"seed{i}" / "progress.csv" for i in range(2)]
    while not all(r.is_file() for r in runs):
        time.sleep(0.2)
    signal.pthread_kill(threading.get_ident(), signal.SIGINT)

threading.Thread(target=fire, daemon=True).start()
try:
    run_jobs(jobs, out, workers=2, progress=False)
except KeyboardInterrupt:
    sys.exit(130)
"""


@pytest.mark.slow  # about 9 s: make test-slow (the plain Ctrl-C of a sweep stays in make test)
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pthread_kill, /proc")
def test_ctrl_c_that_lands_on_another_thread_still_stops_the_sweep(tmp_path):
    """A SIGINT delivered to a helper thread only flags the main thread; a sweep blocked
    waiting for its workers must still see it, tell them, and end (it once hung)."""
    out = tmp_path / "sw"
    proc = subprocess.Popen([sys.executable, "-c", _SIGNAL_ON_A_THREAD, str(out)], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=sigint_default)
    try:
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    for i in range(2):
        summary = json.loads((out / "default" / f"seed{i}" / "summary.json").read_text())
        assert summary["interrupted"]
