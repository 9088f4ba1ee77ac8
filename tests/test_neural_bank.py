"""The GRU and the learned bank together (detectors.neural_bank, experiments.fit_neural_bank)."""

import dataclasses

import numpy as np
import pytest

from agents.train_detector import TRAIN_SEED
from delay_env import cruise_control, simulate
from delay_env.attacks import StepDelay
from delay_env.plant import LinearPlant, family_loop
from detectors import neural_bank
from detectors.base import shift_inputs
from detectors.learned_bank import SHIPPED_MODEL as SHIPPED_BANK
from detectors.learned_bank import LearnedBankDetector
from detectors.neural import SHIPPED_MODEL as SHIPPED_GRU
from detectors.neural import GRUModel, NeuralDelayDetector
from detectors.neural_bank import NeuralBankDetector, load_offsets, offset_key
from detectors.registry import load_detector
from experiments.fit_neural_bank import OFFSET_GROUP, clean_scenario, fit_offset
from experiments.learned_detectors import HOLDOUT_MODEL


def _runs(n_runs=6, n_steps=200, seed=5):
    controller, noise_after_channel = family_loop("realistic")
    traj = simulate(cruise_control(), controller, StepDelay(8, (60, 120)), n_runs, n_steps, seed,
                    noise_after_channel=noise_after_channel)
    return traj.u[..., 0], traj.y[..., 0]


def test_statistic_is_the_larger_of_the_bank_cusum_and_the_shifted_gru_log_odds():
    u, y = _runs()
    detector = NeuralBankDetector(offset=9.0, threshold=8.0)
    result = detector.run(u, y)
    bank = LearnedBankDetector().run(u, y).statistic
    p = NeuralDelayDetector().run(u, y).statistic
    expected = np.maximum(bank, np.log(p / (1.0 - p)) + 9.0)  # written out: logit p = log(p / (1 - p))
    np.testing.assert_allclose(result.statistic, expected, rtol=1e-9, atol=1e-9)
    assert np.array_equal(result.alarm, result.statistic >= 8.0)
    from_bank = result.statistic == bank
    assert from_bank.any() and (~from_bank).any()  # both parts decide some steps: the check can fail


def test_streaming_equals_batch_whatever_the_batch_and_reset_runs_restarts_only_those_runs():
    u, y = _runs()
    detector = NeuralBankDetector()
    batch = detector.run(u, y).statistic
    detector.reset(len(y))
    u_prev = shift_inputs(u)
    streamed = np.stack([detector.update(None if t == 0 else u_prev[:, t], y[:, t])[0] for t in range(y.shape[1])], 1)
    np.testing.assert_allclose(streamed, batch, rtol=1e-9, atol=1e-9)
    for rows in (slice(0, 1), slice(2, 6)):
        np.testing.assert_allclose(detector.run(u[rows], y[rows]).statistic, batch[rows], rtol=1e-12, atol=1e-12)
    detector.reset(len(y))
    for t in range(50):
        detector.update(None if t == 0 else u_prev[:, t], y[:, t])
    detector.reset_runs(np.array([1, 4]))
    fresh = NeuralBankDetector()
    fresh.reset(2)
    for t in range(50, 80):
        both, _ = detector.update(u_prev[:, t], y[:, t])
        alone, _ = fresh.update(None if t == 50 else u_prev[[1, 4], t], y[[1, 4], t])
        np.testing.assert_allclose(both[[1, 4]], alone, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(both[[0, 2, 3, 5]], streamed[[0, 2, 3, 5], t], rtol=1e-9, atol=1e-9)


def test_shipped_offsets_belong_to_the_shipped_files_and_a_stale_pair_is_refused(tmp_path, monkeypatch):
    table = load_offsets()["offsets"]
    for gru in (SHIPPED_GRU, HOLDOUT_MODEL):
        fitted = table[offset_key(gru, SHIPPED_BANK)]
        assert fitted["neural_model"] == gru.name and fitted["runs"] >= 1000
        assert fitted["offset"] == pytest.approx(fitted["bank_quantile"] - fitted["gru_log_odds_quantile"])
    assert load_detector("neural-bank").offset == table[offset_key(SHIPPED_GRU, SHIPPED_BANK)]["offset"]
    held_out = load_detector(f"neural-bank:{HOLDOUT_MODEL}")
    assert held_out.offset == table[offset_key(HOLDOUT_MODEL, SHIPPED_BANK)]["offset"]
    shipped = GRUModel.load(SHIPPED_GRU)  # "retrained": another file, whose offset was never fitted
    retrained = dataclasses.replace(shipped, config={**shipped.config, "seed": 1}).save(tmp_path / "gru.npz")
    with pytest.raises(ValueError, match="no fitted offset .*experiments.fit_neural_bank"):
        NeuralBankDetector(neural_model=retrained)
    assert NeuralBankDetector(neural_model=retrained, offset=1.0).offset == 1.0
    with pytest.raises(ValueError, match="offset"):
        NeuralBankDetector(offset=float("nan"))
    with pytest.raises(ValueError, match="threshold"):
        NeuralBankDetector(threshold=float("inf"))
    with pytest.raises(ValueError, match="plant"):
        NeuralBankDetector(plant=LinearPlant(A=[[0.9]], B=[[1.0]], C=[[1.0]], Q=[[1.0]], R=[[0.01]], dt=0.1))
    monkeypatch.setattr(neural_bank.LearnedBankDetector, "version", neural_bank.LearnedBankDetector.version + 1)
    # a changed statistic: the offset is stale
    with pytest.raises(ValueError, match="no fitted offset"):
        NeuralBankDetector()


def test_offset_is_the_difference_of_the_clean_peak_quantiles_from_training_seeds():
    scenario = clean_scenario()
    assert scenario.seed == TRAIN_SEED + OFFSET_GROUP and scenario.schedule.__class__.__name__ == "NoAttack"
    from experiments.select_detector import simulate_scenario

    traj = simulate_scenario(scenario, 40)
    u, y = traj.u[:, :400, 0], traj.y[:, :400, 0]
    fitted = fit_offset(SHIPPED_GRU, SHIPPED_BANK, u, y, fa_budget=0.1)
    bank_peak = LearnedBankDetector().run(u, y).statistic.max(axis=1)
    p_peak = NeuralDelayDetector().run(u, y).statistic.max(axis=1)  # logit is increasing: peak of p, then logit
    expected = np.quantile(bank_peak, 0.9) - np.quantile(np.log(p_peak / (1 - p_peak)), 0.9)
    assert fitted["offset"] == pytest.approx(expected, rel=1e-9)
    assert fit_offset(SHIPPED_GRU, SHIPPED_BANK, u, y, fa_budget=0.1) == fitted  # deterministic
    assert fit_offset(SHIPPED_GRU, SHIPPED_BANK, u, y, fa_budget=0.1, bank_peak=bank_peak) == fitted
