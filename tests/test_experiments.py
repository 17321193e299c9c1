import json

import numpy as np
import pytest

from rlfoundations import stats
from rlfoundations.cli import main
from rlfoundations.experiments.gradient_probe import probe, weights
from rlfoundations.experiments.sweep import grid, make_jobs, run_jobs
from rlfoundations.experiments.variance import VarianceSettings, run
from rlfoundations.settings import check
from rlfoundations.stats import gradient_stats


def test_iqm_and_summary():
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    s = stats.summarize([1.0, 2.0, 3.0, 4.0])
    assert s.mean == 2.5 and s.median == 2.5 and s.std == pytest.approx(np.std([1, 2, 3, 4],
                                                                               ddof=1))
    assert s.ci_low <= s.mean <= s.ci_high and s.ci_low >= 1.0 and s.ci_high <= 4.0


def test_bootstrap_ci_covers_the_mean_of_normal_samples():
    rng = np.random.default_rng(0)
    covered = 0
    for _ in range(40):
        lo, hi = stats.bootstrap_ci(rng.normal(5.0, 1.0, size=30), n_resamples=500)
        covered += lo <= 5.0 <= hi
    assert covered >= 32  # nominal 95%: at least 80% of 40 intervals cover the truth


def test_compare_detects_a_shift_and_not_a_null():
    rng = np.random.default_rng(1)
    a, b = rng.normal(1.0, 1.0, 40), rng.normal(0.0, 1.0, 40)
    c = stats.compare(a, b)
    assert c["welch_p"] < 0.01 and c["mannwhitney_p"] < 0.01 and c["cohens_d"] > 0.5
    null = stats.compare(rng.normal(size=40), rng.normal(size=40))
    assert null["welch_p"] > 0.01


def test_curve_band_brackets_the_mean():
    curves = np.random.default_rng(2).normal(size=(10, 50)).cumsum(1)
    mean, lo, hi = stats.curve_band(curves)
    np.testing.assert_allclose(mean, curves.mean(0))
    assert np.all(lo <= mean + 1e-12) and np.all(mean <= hi + 1e-12)


def test_probe_weights_hand_worked():
    # two episodes, rewards 1 each: lengths 2 and 1, gamma 0.5
    rewards = np.array([[1.0, 1.0], [1.0, 0.0]])
    valid = np.array([[True, True], [True, False]])
    w = weights(rewards, valid, 0.5)
    np.testing.assert_allclose(w["reward-to-go"], [[1.5, 1.0], [1.0, 0.0]])
    np.testing.assert_allclose(w["total return"], [[1.5, 1.0], [1.5, 0.0]])
    # leave-one-out baseline at t = 0: the other episode's G_0; at t = 1 nobody else is alive
    np.testing.assert_allclose(w["G_t - b"], [[0.5, -0.5], [1.0, 0.0]])
    np.testing.assert_allclose(w["normalized G_t"][:, 0], [1 / np.sqrt(0.125) * 0.25,
                                                           -1 / np.sqrt(0.125) * 0.25],
                               rtol=1e-6)


def test_gradient_stats_on_known_vectors():
    g = np.array([[1.0, 0.0], [3.0, 0.0]])
    s = gradient_stats(g)
    assert s["mean_norm"] == 2.0 and s["total_variance"] == 1.0
    assert s["relative_variance"] == 0.25 and s["mean_cosine"] == pytest.approx(1.0)


def test_probe_runs_on_cartpole():
    r = probe("CartPole-v1", episodes=8, seed=0)
    assert set(r) == {"total return", "reward-to-go", "normalized G_t", "G_t - b", "_episodes"}
    assert all(r[k]["total_variance"] > 0 for k in r if not k.startswith("_"))


def test_grid_and_jobs(tmp_path):
    configs = grid({"lr": [1e-3, 3e-3], "normalize_returns": [True, False]})
    assert len(configs) == 4 and {"lr": 3e-3, "normalize_returns": False} in configs
    jobs = make_jobs("reinforce", configs, range(2), tmp_path)
    assert len(jobs) == 8 and len({j.run_dir for j in jobs}) == 8


def test_sweep_in_worker_processes_runs_resumes_and_keeps_results(tmp_path):
    """Two worker processes share the four jobs; the results come back in job order,
    whichever worker finished first."""
    jobs = make_jobs("reinforce", grid({"lr": [1e-3, 2e-3]}), range(2), tmp_path,
                     common={"episodes": 3, "eval_episodes": 2})
    results = run_jobs(jobs, tmp_path, workers=2, progress=False)
    assert [(r["label"], r["seed"]) for r in results] == [
        ("lr=0.001", 0), ("lr=0.001", 1), ("lr=0.002", 0), ("lr=0.002", 1)]
    assert all(r["episodes"] == 3 for r in results)
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert saved["finished"] == 4
    stamp = (tmp_path / "lr=0.001" / "seed0" / "summary.json").stat().st_mtime_ns
    again = run_jobs(jobs, tmp_path, workers=1, progress=False)  # all done: nothing reruns
    assert again == results
    assert (tmp_path / "lr=0.001" / "seed0" / "summary.json").stat().st_mtime_ns == stamp


def test_sweep_rejects_bad_backend(tmp_path):
    with pytest.raises(ValueError, match="backend must be 'local' or 'ray'"):
        run_jobs([], tmp_path, backend="slurm")


def test_variance_experiment_small(tmp_path):
    s = VarianceSettings(seeds=2, episodes=12, last=5, window=3, workers=1, probe_episodes=4,
                         out=str(tmp_path))
    result = run(s, progress=False)
    assert set(result["arms"]) == {"normalized", "raw"}
    assert result["arms"]["raw"]["final"]["n"] == 2
    assert 0.0 <= result["comparison_final"]["welch_p"] <= 1.0
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tmp_path / "variance.json").read_text())["settings"]["seeds"] == 2


def test_variance_settings_errors():
    with pytest.raises(ValueError, match="seeds must be >= 2"):
        check(VarianceSettings(seeds=1))
    with pytest.raises(ValueError, match=r"last \(600\) cannot exceed episodes \(500\)"):
        check(VarianceSettings(last=600))


def test_sweep_cli_checks_settings_before_running(tmp_path, capsys):
    code = main(["sweep", "reinforce", "--grid", "lr=0.001,-1", "--out", str(tmp_path)])
    assert code == 2 and "'lr': input should be greater than 0" in capsys.readouterr().err
    code = main(["sweep", "reinforce", "--grid", "lr", "--out", str(tmp_path)])
    assert code == 2 and "expected KEY=VALUE" in capsys.readouterr().err


@pytest.mark.slow  # Ray starts in about 6 s; the real-cluster tests are slow too
def test_sweep_on_ray(tmp_path):
    pytest.importorskip("ray")
    jobs = make_jobs("reinforce", grid({"normalize_returns": [True, False]}), range(1),
                     tmp_path, common={"episodes": 2, "eval_episodes": 2})
    results = run_jobs(jobs, tmp_path, workers=2, backend="ray", progress=False)
    assert [r["label"] for r in results] == ["normalize_returns=True",
                                             "normalize_returns=False"]
    assert all(r["episodes"] == 2 for r in results)


def test_gradient_variance_cli_tabular(capsys):
    assert main(["experiment", "gradient-variance", "--mdp", "three-state", "--episodes",
                 "3000", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["_exact"]["grad_norm"] > 0
    assert report["lesson"]["bias"] > 10 * report["lesson"]["bias_se"]
    assert report["baseline"]["total_variance"] < report["discounted"]["total_variance"]


def test_gradient_variance_cli_cartpole(capsys):
    assert main(["experiment", "gradient-variance", "--episodes", "6", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["_episodes"]["count"] == 6 and report["reward-to-go"]["mean_norm"] > 0


def test_resume_refuses_a_folder_with_other_settings(tmp_path):
    from rlfoundations.experiments.sweep import _run_job  # what a worker runs, in-process

    jobs = make_jobs("reinforce", [{}], range(1), tmp_path,
                     common={"episodes": 2, "eval_episodes": 2})
    assert _run_job(jobs[0])["status"] == "ok"
    other = make_jobs("reinforce", [{}], range(1), tmp_path,
                      common={"episodes": 3, "eval_episodes": 2})
    with pytest.raises(ValueError, match=r"holds a run with other settings \(episodes\)"):
        run_jobs(other, tmp_path, workers=1, progress=False)


def test_probe_episodes_checked_before_running():
    with pytest.raises(ValueError, match="probe_episodes must be 0"):
        check(VarianceSettings(probe_episodes=1))
