"""Against a real local Ray cluster whose head was started from another
folder than the driver's, every run lands under the driver's --out; a worker that dies
mid-trial is retried, then recorded as failed, and the sweep goes on."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).with_name("ray")
# this checkout's code (and tests.faulty_envs) for the driver and the cluster's workers
PYTHONPATH = os.pathsep.join([str(ROOT / "src"), str(ROOT)])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cluster(tmp_path):
    """``ray start --head --block`` in folder A, in its own session: ended (that session's
    processes only, never a broad ``ray stop``) at the end. Yields A, the address, and the
    session's id (its workers are in it)."""
    if not RAY.is_file():
        pytest.skip("no ray command in this environment")
    head = tmp_path / "A"
    head.mkdir()
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="rlfray", dir="/tmp")  # short: Ray's socket paths
    proc = subprocess.Popen(
        [str(RAY), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"],
        cwd=head, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        env=dict(os.environ, PYTHONPATH=PYTHONPATH, RAY_USAGE_STATS_ENABLED="0"))
    try:
        end = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < end, "ray head did not start"
                time.sleep(0.5)
        yield head, f"127.0.0.1:{port}", proc.pid
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(15)
                break
            except subprocess.TimeoutExpired:
                continue
        shutil.rmtree(temp, ignore_errors=True)


def _rlf_env() -> dict:
    return dict(os.environ, PYTHONPATH=PYTHONPATH, RAY_USAGE_STATS_ENABLED="0")


def _rlf(args: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rlfoundations", *args], cwd=cwd,
                          env=_rlf_env(), capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_runs_land_under_the_drivers_out(cluster, tmp_path):
    head, address, _ = cluster
    driver = tmp_path / "B"
    driver.mkdir()
    args = ["sweep", "reinforce", "--grid", "normalize_returns=true,false", "--set",
            "episodes=3", "--set", "eval_every=0", "--set", "eval_episodes=2", "--seeds", "1",
            "--backend", "ray", "--ray-address", address, "--out", "sw2"]
    done = _rlf(args, driver)
    assert done.returncode == 0, done.stderr
    assert not (head / "sw2").exists()
    runs = sorted(p.parent for p in (driver / "sw2").rglob("summary.json"))
    assert len(runs) == 2
    for run in runs:
        assert {"config.json", "progress.csv", "model.safetensors"} <= {
            p.name for p in run.iterdir()}
        assert json.loads((run / "config.json").read_text())["run_dir"] == str(
            run.relative_to(driver))
    stamps = [(r / "summary.json").stat().st_mtime_ns for r in runs]
    again = _rlf(args, driver)  # a rerun finds them all done
    assert again.returncode == 0, again.stderr
    assert [(r / "summary.json").stat().st_mtime_ns for r in runs] == stamps
    variance = _rlf(["experiment", "variance", "--seeds", "2", "--episodes", "4", "--last",
                     "2", "--window", "2", "--probe-episodes", "0", "--backend", "ray",
                     "--ray-address", address, "--out", "var"], driver)
    assert variance.returncode == 0, variance.stderr
    assert (driver / "var" / "variance.json").is_file() and not (head / "var").exists()
    # with a cluster running, --backend ray and no address starts a Ray of its own
    local = _rlf(["sweep", "reinforce", "--set", "episodes=2", "--set", "eval_every=0",
                  "--set", "eval_episodes=2", "--seeds", "1", "--backend", "ray", "--out",
                  "sw3"], driver)
    assert local.returncode == 0, local.stderr
    assert len(list((driver / "sw3").rglob("summary.json"))) == 1


def _running_trials(session: int) -> list[int]:
    """The processes of the cluster's session that run a sweep's trial now (Ray titles a
    worker by the task it runs: ray::_run_remote)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            sid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[3])
            title = (proc / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if sid == session and b"_run_remote" in title:
            pids.append(int(proc.name))
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_ray_worker_killed_mid_trial_is_retried_then_recorded(cluster, tmp_path):
    """SIGKILL of the worker running a trial (Ray's WorkerCrashedError): Ray runs the task
    again and the run lands complete. A trial whose worker dies every time (an env that
    kills its process) is recorded as failed, with Ray's error, after its retries; the
    trial beside it finishes, and the sweep reports both (exit 1)."""
    _, address, session = cluster
    driver = tmp_path / "B"
    driver.mkdir()
    common = ["--set", "eval_every=0", "--set", "eval_episodes=2", "--seeds", "1",
              "--backend", "ray", "--ray-address", address]
    sweep = subprocess.Popen(
        [sys.executable, "-m", "rlfoundations", "sweep", "reinforce", "--set",
         "episodes=200", *common, "--out", "killed"], cwd=driver, env=_rlf_env(),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 120
        while not (pids := _running_trials(session)):
            assert sweep.poll() is None and time.monotonic() < end, "no trial started"
            time.sleep(0.2)
        time.sleep(1.0)  # into the trial
        os.kill(pids[0], signal.SIGKILL)
        out, err = sweep.communicate(timeout=300)
    finally:
        sweep.kill()
    assert sweep.returncode == 0, err
    summary = json.loads((driver / "killed" / "default" / "seed0" / "summary.json"
                          ).read_text())
    assert summary["episodes"] == 200  # run again from the start, on another worker
    crashing = _rlf(["sweep", "reinforce", "--grid",
                     "env=CartPole-v1,tests.faulty_envs:Crashing-v0", "--set", "episodes=10",
                     *common, "--out", "crash"], driver, timeout=300)
    assert crashing.returncode == 1, crashing.stderr
    results = json.loads((driver / "crash" / "sweep.json").read_text())["results"]
    status = {r["label"]: r for r in results}
    assert status["env=CartPole-v1"]["status"] == "ok"
    failed = status["env=tests.faulty_envs:Crashing-v0"]
    assert failed["status"] == "failed" and "WorkerCrashedError" in failed["error"]
    assert "WorkerCrashedError" in crashing.stdout
