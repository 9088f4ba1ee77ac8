import numpy as np
import pytest
import scipy.stats
from filterpy.kalman import KalmanFilter

from delay_env import NoAttack, ProportionalController, StepDelay, cruise_control, simulate
from detectors import (
    ChiSquareDetector,
    CUSUMDetector,
    IMMDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)
from detectors.kalman import stationary_kalman
from detectors.registry import ProtocolAdapter, load_detector

PLANT = cruise_control()
ALL = [ChiSquareDetector, CUSUMDetector, MultipleHypothesisDetector, ShiryaevDelayDetector]


@pytest.fixture(scope="module")
def attacked():
    return simulate(PLANT, ProportionalController(), StepDelay(delay=2, start=600), 40, 1200, seed=21)


def filterpy_stationary_stream(y, u, x0):
    """Independent stationary filter (filterpy, started at the stationary covariance): innovations, S."""
    st = stationary_kalman(PLANT)
    kf = KalmanFilter(dim_x=1, dim_z=1, dim_u=1)
    kf.F, kf.B, kf.H, kf.Q, kf.R = PLANT.A, PLANT.B, PLANT.C, PLANT.Q, PLANT.R
    kf.x, kf.P = np.array([[x0]]), st.P_filt.copy()
    innov, loglik = [], []
    for t in range(1, len(y)):
        kf.predict(u=np.array([[u[t - 1]]]))
        kf.update(np.array([[y[t]]]))
        innov.append(kf.y[0, 0] ** 2 / kf.S[0, 0])
        loglik.append(kf.log_likelihood)
    return np.array(innov), np.array(loglik)


def test_chi_square_and_cusum_statistics_match_an_independent_filter(attacked):
    y, u, x0 = attacked.y[0, :, 0], attacked.u[0, :, 0], attacked.x[0, 0, 0]
    nis, _ = filterpy_stationary_stream(y, u, x0)
    nis = np.concatenate([[0.0], nis])
    chi = ChiSquareDetector(PLANT, window=7).run(attacked.u[:1], attacked.y[:1], x0=x0)
    expected = np.array([nis[max(0, t - 6): t + 1].sum() for t in range(len(y))])
    np.testing.assert_allclose(chi.statistic[0], expected, rtol=1e-9)
    cusum = CUSUMDetector(PLANT, drift=0.5, threshold=30.0).run(attacked.u[:1], attacked.y[:1], x0=x0)
    g, expected = 0.0, [0.0]
    for t in range(1, len(y)):
        g = max(0.0, g + nis[t] - 1.0 - 0.5)
        expected.append(g)
    np.testing.assert_allclose(cusum.statistic[0], expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(cusum.alarm, cusum.statistic >= 30.0)


def test_chi_square_calibration_under_no_attack():
    traj = simulate(PLANT, ProportionalController(), NoAttack(), 200, 1000, seed=4)
    det = ChiSquareDetector(PLANT, window=10, false_alarm_rate=0.05)
    assert det.threshold == pytest.approx(scipy.stats.chi2.isf(0.05, 10))
    stat = det.run(traj.u, traj.y, x0=traj.x[:, 0]).statistic
    sample = stat[:, 100::10].ravel()  # non-overlapping windows: independent
    rate = (sample >= det.threshold).mean()
    assert abs(rate - 0.05) < 4 * np.sqrt(0.05 * 0.95 / sample.size)
    assert abs(sample.mean() - 10.0) < 4 * np.sqrt(20.0 / sample.size)


def test_multiple_hypothesis_equals_imm_without_transitions(attacked):
    # no mixing and no Markov transitions is the IMM with the identity transition matrix
    u, y = attacked.u[:, :400], attacked.y[:, :400]
    mht = MultipleHypothesisDetector(PLANT, pi0=0.9).run(u, y)
    imm = IMMDelayDetector(PLANT, transition=np.eye(11), backend="numpy").run(u, y)
    np.testing.assert_allclose(mht.statistic, imm.statistic, rtol=1e-9, atol=1e-12)


def test_shiryaev_recursion_matches_the_textbook_form_for_one_delay(attacked):
    y, u, x0 = attacked.y[0, :, 0], attacked.u[0, :, 0], attacked.x[0, 0, 0]
    det = ShiryaevDelayDetector(PLANT, max_delay=1, rho=0.01, threshold=0.5)
    stat = det.run(attacked.u[:1], attacked.y[:1], x0=x0).statistic[0]
    # hypothesis 0 at estimation time te uses y[te], hypothesis 1 uses y[te + 1] (N = 1)
    _, l0 = filterpy_stationary_stream(y[:-1], u[:-1], x0)
    _, l1 = filterpy_stationary_stream(np.concatenate([[x0], y[2:]]), u[:-1], x0)
    p, expected = 0.0, [1.0, 1.0]
    for t in range(len(l0)):
        p_tilde = p + (1 - p) * 0.01
        lr = np.exp(l1[t] - l0[t])
        p = p_tilde * lr / (p_tilde * lr + 1 - p_tilde)
        expected.append(1 - p)
    np.testing.assert_allclose(stat, expected, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_baselines_detect_the_step_attack(cls, attacked):
    res = cls(PLANT).run(attacked.u, attacked.y, x0=attacked.x[:, 0])
    t = np.arange(attacked.n_steps)
    before, after = res.alarm[:, (t > 20) & (t < 600)], res.alarm[:, t >= 600]
    assert after.mean() > 5 * before.mean()
    kw = {"forgetting": 0.9} if cls is MultipleHypothesisDetector else {}
    late = cls(PLANT, **kw).run(attacked.u, attacked.y, x0=attacked.x[:, 0]).alarm[:, 600:700]
    assert late.any(axis=1).mean() >= 0.9  # most runs alarm within 10 s of the onset


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_baselines_streaming_equals_batch_and_reject_nan(cls, attacked):
    det = cls(PLANT)
    batch = det.run(attacked.u[:3, :200], attacked.y[:3, :200])
    det.reset(3)
    stream = np.stack([det.update(None if t == 0 else attacked.u[:3, t - 1], attacked.y[:3, t])[0]
                       for t in range(200)], axis=1)
    np.testing.assert_array_equal(stream, batch.statistic)
    y = attacked.y[:3, :50, 0].copy()
    y[1, 30] = np.nan
    with pytest.raises(ValueError, match="y .*run 1, time 30"):
        det.run(attacked.u[:3, :50, 0], y)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: ChiSquareDetector(PLANT, window=0), "window"),
        (lambda: ChiSquareDetector(PLANT, false_alarm_rate=1.0), "false_alarm_rate"),
        (lambda: ChiSquareDetector(PLANT, threshold=np.nan), "threshold"),
        (lambda: CUSUMDetector(PLANT, drift=-1.0), "drift"),
        (lambda: CUSUMDetector(PLANT, threshold=0.0), "threshold"),
        (lambda: MultipleHypothesisDetector(PLANT, forgetting=0.0), "forgetting"),
        (lambda: MultipleHypothesisDetector(PLANT, threshold=1.5), "threshold"),
        (lambda: ShiryaevDelayDetector(PLANT, rho=0.0), "rho"),
        (lambda: ShiryaevDelayDetector("car"), "plant"),
    ],
)
def test_baseline_bad_parameters(make, field):
    with pytest.raises(ValueError, match=field):
        make()


class DuckDetector:
    """A user detector that only implements the protocol's reset/update/threshold."""

    def __init__(self, threshold: float = 0.5):
        self.threshold = threshold

    def reset(self, n_runs, x0=None):
        self.n = n_runs

    def update(self, u_prev, y_t):
        stat = np.asarray(y_t, dtype=float).reshape(self.n) / 100.0
        return stat, stat <= self.threshold


def test_registry_loads_builtins_and_import_paths(attacked):
    det = load_detector("imm", plant=PLANT, threshold=0.3)
    assert isinstance(det, IMMDelayDetector) and det.threshold == 0.3
    assert isinstance(load_detector("cusum", plant=PLANT), CUSUMDetector)
    duck = load_detector("tests.test_baselines:DuckDetector", threshold=0.59)
    assert isinstance(duck, ProtocolAdapter) and duck.threshold == 0.59
    res = duck.run(attacked.u[:2, :30], attacked.y[:2, :30])
    np.testing.assert_allclose(res.statistic, attacked.y[:2, :30, 0] / 100)
    np.testing.assert_array_equal(res.alarm, res.statistic <= 0.59)
    same = load_detector("detectors.baselines:CUSUMDetector", plant=PLANT)
    assert isinstance(same, CUSUMDetector)
    for spec, field in [("nope", "unknown detector"), ("no_such_module:X", "cannot import"),
                        ("detectors:Missing", "no attribute"), ("builtins:dict", "lacks")]:
        with pytest.raises(ValueError, match=field):
            load_detector(spec)
