import numpy as np
import pytest

from detectors.metrics import evaluate, first_alarm, wilson_interval


def alarms(rows, n_steps=10):
    out = np.zeros((len(rows), n_steps), dtype=bool)
    for r, steps in enumerate(rows):
        out[r, steps] = True
    return out


def test_hand_made_sequences():
    # onsets: 4, 4, 4, 6, never (n_steps = 10)
    a = alarms([[6, 7], [2, 5], [], [6], [3, 8]])
    onset = np.array([4, 4, 4, 6, 10])
    tau, censored = first_alarm(a)
    np.testing.assert_array_equal(tau, [6, 2, 10, 6, 3])
    np.testing.assert_array_equal(censored, [False, False, True, False, False])
    m = evaluate(a, onset, dt=0.5)
    assert m.n_runs == 5 and m.n_attacked == 4 and m.n_censored == 1
    assert m.pfa == pytest.approx(2 / 5)  # runs 1 (alarm at 2 < 4) and 4 (never attacked, alarm at 3)
    # ADD over attacked, uncensored runs: max(0, tau - t*) = 2, 0, 0 steps -> 1.0, 0, 0 s
    assert m.add == pytest.approx(1.0 / 3)
    assert m.add_se == pytest.approx(np.std([1.0, 0, 0], ddof=1) / np.sqrt(3))
    # true detections: runs 0 (2 steps) and 3 (0 steps)
    assert m.conditional_add == pytest.approx(0.5)
    assert m.detection_rate == pytest.approx(2 / 4)
    # pre-onset steps: 4 + 4 + 4 + 6 + 10 = 28; alarm steps before onset: run 1 step 2, run 4 steps 3, 8
    assert m.false_alarm_rate_per_step == pytest.approx(3 / 28)
    assert m.arl_per_step == pytest.approx(0.5 / (3 / 28))
    assert m.arl_per_episode == pytest.approx(0.5 / 0.4)
    assert m.pfa_low < m.pfa < m.pfa_high


def test_no_alarm_at_all():
    m = evaluate(np.zeros((3, 5), dtype=bool), np.array([2, 2, 5]), dt=0.1)
    assert m.pfa == 0.0 and m.n_censored == 2 and np.isnan(m.add) and m.detection_rate == 0.0
    assert m.arl_per_step == np.inf and m.pfa_low == 0.0


def test_wilson_interval_known_values():
    low, high = wilson_interval(5, 100)
    assert low == pytest.approx(0.02154, abs=1e-4) and high == pytest.approx(0.11175, abs=1e-4)
    assert wilson_interval(0, 50)[0] == 0.0
    assert all(np.isnan(wilson_interval(0, 0)))


def test_metrics_bad_input():
    with pytest.raises(ValueError, match="alarm"):
        evaluate(np.zeros((2, 3)), np.array([1, 1]), dt=0.1)
    with pytest.raises(ValueError, match="onset"):
        evaluate(np.zeros((2, 3), dtype=bool), np.array([1.0, 1.0]), dt=0.1)
    with pytest.raises(ValueError, match="dt"):
        evaluate(np.zeros((2, 3), dtype=bool), np.array([1, 1]), dt=0.0)


def test_burn_in_and_early_stop():
    a = alarms([[1, 6], [2], [7]])
    onset = np.array([5, 5, 5])
    m = evaluate(a, onset, dt=1.0, counted_from=3)
    # run 0: alarm at 1 ignored, first counted at 6 (true detection, 1 s); run 1: ignored, censored
    assert m.pfa == 0.0 and m.n_censored == 1 and m.conditional_add == pytest.approx(1.5)
    assert m.false_alarm_rate_per_step == 0.0  # steps 3, 4 of each run, no alarm there
    # run stopped early after its first alarm: only the observed steps count in the per-step rate
    m = evaluate(alarms([[2], [3]], n_steps=10), np.array([8, 8]), dt=1.0, observed=np.array([5, 10]))
    assert m.false_alarm_rate_per_step == pytest.approx(2 / (5 + 8))
    with pytest.raises(ValueError, match="whole horizon"):
        evaluate(alarms([[], [3]], n_steps=10), np.array([8, 8]), dt=1.0, observed=np.array([5, 10]))
