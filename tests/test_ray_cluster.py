"""Against a real local Ray cluster whose head was started from another
folder than the driver's, every run lands under the driver's --out."""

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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cluster(tmp_path):
    """``ray start --head --block`` in folder A, in its own session: ended (that session's
    processes only, never a broad ``ray stop``) at the end."""
    if not RAY.is_file():
        pytest.skip("no ray command in this environment")
    head = tmp_path / "A"
    head.mkdir()
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="rlfray", dir="/tmp")  # short: Ray's socket paths
    proc = subprocess.Popen(
        [str(RAY), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"],
        cwd=head, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        end = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < end, "ray head did not start"
                time.sleep(0.5)
        yield head, f"127.0.0.1:{port}"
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


def _rlf(args: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    return subprocess.run([sys.executable, "-m", "rlfoundations", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_runs_land_under_the_drivers_out(cluster, tmp_path):
    head, address = cluster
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
