"""The RLHF miniature: losses and estimators by hand, the token MDP's returns, a short run."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest
import torch

from rlfoundations.advantages import discounted_cumsum
from rlfoundations.cli import main
from rlfoundations.rlhf.finetune import baseline, exact_kl, kl_k1, kl_k3, token_rewards
from rlfoundations.rlhf.language import lengths, make_language
from rlfoundations.rlhf.preferences import (
    bradley_terry_labels,
    bradley_terry_loss,
    gold_score,
    pair_accuracy,
)
from rlfoundations.rlhf.run import execute, prepare
from rlfoundations.rlhf.settings import RLHFSettings
from rlfoundations.runs import read_json, read_progress

TINY = RLHFSettings(corpus_size=1500, pretrain_epochs=4, pairs=800, heldout_pairs=400,
                    rm_epochs=5, steps=40, prompts_per_step=8, eval_samples=256,
                    probe_sequences=16, quiet=True, save=False)


def test_bradley_terry_loss_by_hand():
    r_w, r_l = torch.tensor([2.0, 0.0, 0.5]), torch.tensor([0.0, 0.0, 1.0])
    # -log sigma(2) = log(1 + e^-2), -log sigma(0) = log 2, -log sigma(-0.5) = log(1 + e^0.5)
    want = (math.log1p(math.exp(-2)) + math.log(2) + math.log1p(math.exp(0.5))) / 3
    assert want == pytest.approx(0.5981, abs=1e-4)
    assert bradley_terry_loss(r_w, r_l).item() == pytest.approx(want, rel=1e-6)


def test_bradley_terry_labels_follow_sigma_of_the_gold_gap():
    rng = np.random.default_rng(0)
    ga, gb = np.full(20000, 1.0), np.zeros(20000)
    frac = bradley_terry_labels(ga, gb, 0.5, rng).mean()
    assert frac == pytest.approx(1 / (1 + math.exp(-2.0)), abs=0.01)  # sigma(1 / 0.5)
    assert bradley_terry_labels(ga, gb, 0.0, rng).all()  # noiseless: the higher gold wins
    assert pair_accuracy([1, 0, 2], [0, 1, 2], np.array([True, True, False])) == 0.5


def test_kl_estimators_by_hand():
    logp, logp_ref = torch.log(torch.tensor([0.5])), torch.log(torch.tensor([0.25]))
    assert kl_k1(logp, logp_ref).item() == pytest.approx(math.log(2))
    # rho = 0.25 / 0.5: k3 = (rho - 1) - log rho = -0.5 + log 2
    assert kl_k3(logp, logp_ref).item() == pytest.approx(-0.5 + math.log(2))
    # both average to KL(p || q) under a ~ p; exact_kl is that sum over the vocabulary
    p, q = torch.tensor([0.5, 0.3, 0.2]), torch.tensor([0.2, 0.3, 0.5])
    kl = 0.5 * math.log(2.5) + 0.2 * math.log(0.4)  # 0.2749
    for est in (kl_k1, kl_k3):
        assert (p * est(p.log(), q.log())).sum().item() == pytest.approx(kl, rel=1e-5)
    got = exact_kl(p.log()[None, None], q.log()[None, None], torch.ones(1, 1))
    assert got.item() == pytest.approx(kl, rel=1e-5)
    assert kl_k3(q.log(), p.log()).min().item() >= 0  # k3 is never negative; k1 can be
    assert kl_k1(q.log(), p.log()).min().item() < 0


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_token_mdp_returns_are_the_discounted_returns(gamma):
    score = np.array([1.0, 2.0])
    kl = np.array([[0.1, -0.2, 0.3, 0.0], [0.4, 0.5, 0.0, 0.0]])  # (N, T), 0 past the end
    n = np.array([3, 2])
    beta = 0.5
    r = token_rewards(score, kl, n, beta)
    want_r = np.array([[-0.05, -0.2], [0.1, 2.0 - 0.25], [1.0 - 0.15, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(r, want_r)
    G = discounted_cumsum(r, gamma)
    # completion 0, by hand: G_0 = r_0 + gamma r_1 + gamma^2 r_2
    assert G[0, 0] == pytest.approx(-0.05 + gamma * 0.1 + gamma**2 * 0.85)
    assert G[1, 1] == pytest.approx(1.75) and G[2, 1] == 0.0
    if gamma == 1.0:  # the return is r_phi minus beta times the completion's KL estimate
        np.testing.assert_allclose(G[0], score - beta * kl.sum(1))


def test_baselines_by_hand():
    G0 = np.array([1.0, 2.0, 3.0, 6.0, 0.0, 0.0, 4.0, 4.0])
    np.testing.assert_allclose(baseline(G0, "rloo", 4),
                               [11 / 3, 10 / 3, 3.0, 2.0, 8 / 3, 8 / 3, 4 / 3, 4 / 3])
    np.testing.assert_allclose(baseline(G0, "mean", 4), np.full(8, 2.5))
    np.testing.assert_allclose(baseline(G0, "none", 4), np.zeros(8))
    with pytest.raises(ValueError, match="baseline"):
        baseline(G0, "value", 4)


def test_gold_score_by_hand():
    lang = make_language(max_len=16)
    g0, g1 = (int(t) + lang.first_content for t in lang.good[:2])
    b0 = int(lang.bad[0]) + lang.first_content
    other = next(t for t in range(lang.vocab) if t not in lang.good and t not in lang.bad)
    o = other + lang.first_content
    eos = lang.eos
    seqs = np.full((3, 16), eos)
    seqs[0, :5] = [g0, g0, g1, b0, o]   # 2 distinct good (the repeat earns nothing), 1 bad
    seqs[1, :14] = [g0] + [o] * 13       # 14 tokens: 1 good, 2 past the 12 allowed
    seqs[2, :] = o                       # truncated at 16 tokens, no EOS
    np.testing.assert_allclose(gold_score(lang, seqs), [2 - 1, 1 - 0.5 * 2, -0.5 * 4])
    np.testing.assert_array_equal(lengths(seqs, eos), [6, 15, 16])


def test_grammar_log_prob_sums_to_one():
    lang = make_language(vocab=8, n_prompts=2, max_len=3, mean_len=1.5, seed=3)
    c0, eos = lang.first_content, lang.eos
    completions = []  # every completion of at most 3 tokens
    for n in (1, 2, 3):
        for toks in itertools.product(range(c0, c0 + lang.vocab), repeat=n):
            completions.append(list(toks) + [eos] * (3 - n))
    completions = np.array(completions)
    for prompt in range(2):
        lp = lang.log_prob(np.full(len(completions), prompt), completions)
        assert np.exp(lp).sum() == pytest.approx(1.0, abs=1e-9)
    sample = lang.sample(np.zeros(200, dtype=int), np.random.default_rng(0))
    assert np.isfinite(lang.log_prob(np.zeros(200, dtype=int), sample)).all()


@pytest.fixture(scope="module")
def prepared():
    torch.set_num_threads(1)
    return prepare(TINY)


def test_short_run_reward_model_beats_chance_and_proxy_rises(prepared, tmp_path):
    m = prepared.metrics
    assert m["pi_ref"]["heldout_nll"] < m["pi_ref"]["grammar_nll"] + 0.5  # uniform: log 29 = 3.4
    rm = m["reward_model"]
    assert rm["heldout_accuracy"] > 0.65 and rm["heldout_gold_ceiling"] > 0.75
    s = dataclasses.replace(TINY, save=True, run_dir=str(tmp_path / "run"))
    summary, rows = execute(s, prepared)
    assert summary["after"]["proxy"] > summary["before"]["proxy"] + 0.4
    assert summary["after"]["gold"] > summary["before"]["gold"]
    assert summary["after"]["kl"] > 0.05 and summary["before"]["kl"] == pytest.approx(0, abs=1e-5)
    assert np.mean([r["proxy"] for r in rows[-10:]]) > np.mean([r["proxy"] for r in rows[:10]])
    run = tmp_path / "run"
    for name in ("config.json", "progress.csv", "summary.json", "models.safetensors",
                 "training.png", "samples_before.txt", "samples_after.txt"):
        assert (run / name).is_file(), name
    assert read_json(run / "summary.json")["after"] == summary["after"]
    assert len(read_progress(run, kind="update")) == TINY.steps
    assert set(summary["gradient_variance"]["at_ref"]) == {"none", "mean", "rloo"}


def test_ppo_update_and_k3_run(prepared):
    s = dataclasses.replace(TINY, update="ppo", kl_estimator="k3", steps=15, beta=0.1,
                            probe_sequences=0)
    summary, rows = execute(s, prepared)
    assert all(math.isfinite(r["loss"]) and r["kl_in_reward"] >= 0 for r in rows)
    assert summary["after"]["proxy"] > summary["before"]["proxy"]


def test_cli_bad_input_is_one_line_exit_2(capsys):
    assert main(["rlhf", "--k", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "k must be >= 2" in err[0]
    assert main(["rlhf", "sweep", "--betas", "0", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "betas" in err[0]


def test_cli_short_run_prints_json_line(tmp_path, capsys):
    code = main(["rlhf", "--quiet", "--corpus-size", "300", "--pretrain-epochs", "1",
                 "--pairs", "100", "--heldout-pairs", "50", "--rm-epochs", "1", "--steps", "2",
                 "--eval-samples", "16", "--probe-sequences", "0",
                 "--run-dir", str(tmp_path / "r")])
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0
    line = json.loads(out[-1])
    assert {"proxy_before", "proxy_after", "gold_before", "gold_after", "kl_after",
            "rm_heldout_accuracy", "rm_gold_ceiling"} <= line.keys()
    assert (tmp_path / "r" / "training.png").is_file()


def test_measuring_does_not_change_the_training(prepared):
    """The evaluation and the variance probe draw from streams of their own."""
    s = dataclasses.replace(TINY, steps=4, eval_samples=32, probe_sequences=0)
    _, rows = execute(s, prepared)
    _, rows_probed = execute(dataclasses.replace(s, eval_samples=64, probe_sequences=8),
                             prepared)
    assert [r["proxy"] for r in rows] == [r["proxy"] for r in rows_probed]
    assert [r["loss"] for r in rows] == [r["loss"] for r in rows_probed]


def test_sweep_writes_its_table_and_plot(tmp_path):
    from rlfoundations.rlhf.settings import SweepSettings
    from rlfoundations.rlhf.sweep import sweep

    base = RLHFSettings(corpus_size=300, pretrain_epochs=1, pairs=100, heldout_pairs=50,
                        rm_epochs=1, steps=3, eval_samples=16, probe_sequences=0, quiet=True)
    result = sweep(SweepSettings(betas=(0.0, 0.5), seeds=2, out=str(tmp_path), base=base))
    assert set(result["per_beta"]) == {"0", "0.5"} and len(result["runs"]) == 4
    assert result["per_beta"]["0"]["gold"]["n"] == 2
    assert read_json(tmp_path / "sweep.json")["per_beta"].keys() == {"0", "0.5"}
    assert (tmp_path / "sweep.png").stat().st_size > 1000
    assert (tmp_path / "s1-beta0.5" / "summary.json").is_file()


def test_the_fine_tuner_does_not_import_gymnasium():
    """RLHF in miniature is a language task: it shares PPO's clipped loss
    (rlfoundations.losses) without pulling in the env stack."""
    import subprocess
    import sys

    code = "import sys, rlfoundations.rlhf.finetune; print('gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"
