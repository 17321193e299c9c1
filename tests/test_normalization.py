import math

import numpy as np
import pytest

from rlfoundations.normalization import ObservationNormalizer, RewardScaler, RunningMeanStd


def test_running_stats_equal_numpy_over_uneven_batches():
    rng = np.random.default_rng(0)
    rms = RunningMeanStd((3,), epsilon=0.0)
    chunks = []
    for n in [1, 7, 2, 100, 3, 1, 50, 13]:
        x = rng.normal(loc=[5.0, -2.0, 100.0], scale=[1.0, 3.0, 0.01], size=(n, 3))
        chunks.append(x)
        rms.update(x)
    data = np.concatenate(chunks)
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-12)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-9)
    assert rms.count == len(data)


def test_running_stats_prior_count_is_sb3s():
    # SB3's prior: mean 0, var 1, count 1e-4; with it the stats are those of the data plus
    # a pseudo-sample of weight 1e-4 at (0, 1), hence close to but not equal to numpy's.
    rms = RunningMeanStd((), epsilon=1e-4)
    x = np.array([1.0, 3.0])
    rms.update(x)
    n = 2 + 1e-4
    assert rms.mean == pytest.approx(4.0 / n, rel=1e-12)
    m2 = 1e-4 * 1.0 + 2 * 1.0 + 2.0**2 * 1e-4 * 2 / n
    assert rms.var == pytest.approx(m2 / n, rel=1e-12)


def test_running_stats_hand_computed():
    rms = RunningMeanStd((), epsilon=0.0)
    rms.update(np.array([1.0, 3.0]))     # mean 2, var 1
    rms.update(np.array([8.0]))          # all: 1, 3, 8 -> mean 4, var (9 + 1 + 16) / 3
    assert rms.mean == pytest.approx(4.0)
    assert rms.var == pytest.approx(26.0 / 3.0)
    with pytest.raises(ValueError, match="batch of shape"):
        rms.update(np.zeros((0,)))


def test_observation_normalizer_hand_computed_and_clipped():
    norm = ObservationNormalizer(2, clip=1.5, epsilon=0.0)
    out = norm(np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 10.0]]))
    # dim 0: mean 2, var 8/3; dim 1: mean 10, var 0 (eps keeps it finite: 0 / sqrt(eps))
    s = np.sqrt(8.0 / 3.0 + 1e-8)
    np.testing.assert_allclose(out, [[-2 / s, 0.0], [0.0, 0.0], [2 / s, 0.0]], rtol=1e-6)
    assert out.dtype == np.float32
    far = norm.normalize(np.array([100.0, 10.0 + 1e-3]))
    np.testing.assert_allclose(far, [1.5, 1.5])  # both clipped: 98 / 1.63 and 1e-3 / 1e-4
    with pytest.raises(ValueError, match="do not end in"):
        norm.normalize(np.zeros((4, 3)))


def test_observation_normalizer_default_clip_is_10():
    norm = ObservationNormalizer(1, epsilon=0.0)
    norm.update(np.array([[0.0], [1.0]]))  # mean 0.5, var 0.25
    assert norm.normalize(np.array([[1e6]]))[0, 0] == pytest.approx(10.0)
    assert norm.normalize(np.array([[-1e6]]))[0, 0] == pytest.approx(-10.0)


def test_observation_normalizer_frozen_does_not_update():
    rng = np.random.default_rng(1)
    norm = ObservationNormalizer(4)
    norm(rng.normal(size=(32, 4)))
    before = norm.state_dict()
    assert norm.eval() is norm and norm.frozen
    batch = rng.normal(3.0, 2.0, size=(16, 4))
    out = norm(batch)
    for k, v in norm.state_dict().items():
        np.testing.assert_array_equal(v, before[k])
    np.testing.assert_allclose(out, norm.normalize(batch))
    norm.train()
    norm(batch)
    assert norm.state_dict()["count"][0] == pytest.approx(before["count"][0] + 16)


def test_observation_normalizer_update_comes_before_normalize():
    norm = ObservationNormalizer(1, eps=0.0, epsilon=0.0)
    out = norm(np.array([[1.0], [3.0]]))  # normalized with the stats that include them
    np.testing.assert_allclose(out[:, 0], [-1.0, 1.0], rtol=1e-6)


def test_state_dict_round_trip_through_safetensors(tmp_path):
    from safetensors.numpy import load_file, save_file

    rng = np.random.default_rng(2)
    norm = ObservationNormalizer(5)
    norm(rng.normal(size=(64, 5)))
    scaler = RewardScaler(3, gamma=0.99)
    for _ in range(10):
        scaler(rng.normal(size=3), rng.random(3) < 0.2)
    state = {f"obs.{k}": v for k, v in norm.state_dict().items()}
    state |= {f"rew.{k}": v for k, v in scaler.state_dict().items()}
    save_file(state, tmp_path / "norm.safetensors")
    loaded = load_file(tmp_path / "norm.safetensors")

    norm2 = ObservationNormalizer(5)
    norm2.load_state_dict({k[4:]: v for k, v in loaded.items() if k.startswith("obs.")})
    x = rng.normal(size=(7, 5))
    np.testing.assert_array_equal(norm2.normalize(x), norm.normalize(x))
    scaler2 = RewardScaler(3, gamma=0.99)
    scaler2.load_state_dict({k[4:]: v for k, v in loaded.items() if k.startswith("rew.")})
    r, d = rng.normal(size=3), np.array([False, True, False])
    np.testing.assert_array_equal(scaler2(r, d), scaler(r, d))
    np.testing.assert_array_equal(scaler2.returns, scaler.returns)
    with pytest.raises(ValueError, match="expected"):
        ObservationNormalizer(4).load_state_dict(norm.state_dict())


def test_reward_scaler_hand_computed():
    s = RewardScaler(1, gamma=0.5, epsilon=0.0)
    # G: 2, then 0.5 * 2 + 4 = 5; Var of {2} is 0, so check the second step
    s(np.array([2.0]), np.array([False]))
    out = s(np.array([4.0]), np.array([False]))
    # returns seen: 2, 5 -> var 2.25 -> 4 / 1.5
    assert out[0] == pytest.approx(4.0 / np.sqrt(2.25 + 1e-8))
    assert s.returns[0] == pytest.approx(5.0)


def test_reward_scaler_resets_return_where_episode_ended():
    s = RewardScaler(2, gamma=0.9, epsilon=0.0)
    s(np.array([1.0, 1.0]), np.array([False, False]))
    s(np.array([1.0, 1.0]), np.array([True, False]))
    np.testing.assert_allclose(s.returns, [0.0, 1.9])
    s(np.array([1.0, 1.0]), np.array([False, False]))
    np.testing.assert_allclose(s.returns, [1.0, 2.71])
    # the statistics saw 1, 1, 1.9, 1.9 (before the reset), 1, 2.71
    seen = np.array([1, 1, 1.9, 1.9, 1, 2.71])
    assert s.rms.var == pytest.approx(seen.var())


def test_reward_scaler_does_not_subtract_mean_and_clips():
    s = RewardScaler(1, gamma=0.0, clip=2.0, epsilon=0.0)
    for r in [10.0, 12.0]:  # gamma 0: G = r; var of {10, 12} = 1
        out = s(np.array([r]), np.array([False]))
    assert out[0] == pytest.approx(2.0)  # 12 / 1 clipped to 2
    assert s.scale(np.array([1.5]))[0] == pytest.approx(1.5)  # no mean subtracted


def test_reward_scaler_frozen_and_invalid_steps_leave_state_alone():
    s = RewardScaler(2, gamma=0.99)
    s(np.array([1.0, -1.0]), np.array([False, False]))
    before = s.state_dict()
    s.eval()
    s(np.array([5.0, 5.0]), np.array([False, False]))
    for k, v in s.state_dict().items():
        np.testing.assert_array_equal(v, before[k])
    s.train()
    s(np.array([0.0, 5.0]), np.array([False, False]), valid=np.array([False, True]))
    assert s.returns[0] == before["returns"][0]
    assert s.returns[1] == pytest.approx(-0.99 + 5.0)
    assert s.rms.count == pytest.approx(before["count"][0] + 1)


def test_reward_scaler_rollout_matches_step_by_step_and_keeps_inputs():
    rng = np.random.default_rng(3)
    rewards = rng.normal(size=(20, 4))
    dones = rng.random((20, 4)) < 0.15
    valid = rng.random((20, 4)) < 0.9
    raw = rewards.copy()
    a, b = RewardScaler(4, 0.98), RewardScaler(4, 0.98)
    out = a.scale_rollout(rewards, dones, valid)
    ref = np.stack([b(rewards[t], dones[t], valid[t]) for t in range(20)])
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(rewards, raw)
    assert not np.allclose(out, rewards)


def _scaler_by_hand(state: dict, gamma, eps, clip, train, rewards, dones, valid):
    """One env's scaler written out in Python floats: G <- gamma G + r, Chan's merge of the
    one-sample batch G (batch variance 0), r / sqrt(Var[G] + eps) clipped, G <- 0 at a done.
    Returns the scaled rewards and the new (G, mean, var, count)."""
    G, mean, var, count = state["G"], state["mean"], state["var"], state["count"]
    out = []
    for r, done, v in zip(rewards, dones, valid, strict=True):
        if train and v:
            G = G * gamma + r
            total = count + 1
            delta = G - mean
            m2 = var * count + 0.0 + delta * delta * (count / total)
            mean = mean + delta * (1 / total)
            var = m2 / total
            count = total
        out.append(min(max(r / math.sqrt(var + eps), -clip), clip))
        if done:
            G = 0.0
    return out, {"G": G, "mean": mean, "var": var, "count": count}


@pytest.mark.parametrize("with_valid", [True, False])
def test_reward_scaler_at_one_env_is_its_formulas_bit_for_bit(with_valid):
    """scale_rollout at one env against the formulas in Python floats: the outputs and the
    state after three rollouts, exactly, frozen for the last; the clip is reached both ways."""
    rng = np.random.default_rng(4)
    a = RewardScaler(1, 0.99, clip=0.3)
    state = {"G": 0.0, "mean": 0.0, "var": 1.0, "count": 1e-4}
    outs = []
    for k in range(3):
        rewards = rng.normal(0.0, 3.0, size=(300, 1))
        dones = rng.random((300, 1)) < 0.02
        valid = rng.random((300, 1)) < 0.95 if with_valid else None
        out = a.scale_rollout(rewards, dones, valid)
        ref, state = _scaler_by_hand(state, 0.99, 1e-8, 0.3, k < 2, rewards[:, 0].tolist(),
                                     dones[:, 0].tolist(),
                                     [True] * 300 if valid is None else valid[:, 0].tolist())
        np.testing.assert_array_equal(out[:, 0], ref)
        outs.append(out)
        assert a.returns[0] == state["G"] and a.rms.count == state["count"]
        assert a.rms.mean == state["mean"] and a.rms.var == state["var"]
        if k == 1:  # frozen: the statistics do not move
            a.eval()
    outs = np.concatenate(outs)
    assert (outs == 0.3).sum() >= 5 and (outs == -0.3).sum() >= 5
