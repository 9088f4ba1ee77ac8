import numpy as np
import pytest
import scipy.stats
from filterpy.kalman import KalmanFilter

from delay_env import LinearPlant, NoAttack, ProportionalController, StepDelay, cruise_control, simulate
from detectors import (
    ChiSquareDetector,
    CUSUMDetector,
    GLRDelayDetector,
    IMMDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)
from detectors.kalman import stationary_kalman
from detectors.registry import BUILTIN, ProtocolAdapter, load_detector

PLANT = cruise_control()
ALL = [ChiSquareDetector, CUSUMDetector, MultipleHypothesisDetector, ShiryaevDelayDetector, GLRDelayDetector]
BACKENDS = ["numba", "numpy"]


@pytest.fixture(scope="module")
def attacked():
    return simulate(PLANT, ProportionalController(), StepDelay(delay=2, start=600), 40, 1200, seed=21)


@pytest.fixture(scope="module")
def short():
    """One attacked run, delay 2 steps from step 60: small enough to compute by hand."""
    traj = simulate(PLANT, ProportionalController(), StepDelay(delay=2, start=60), 1, 120, seed=3)
    return traj.u[0, :, 0], traj.y[0, :, 0], float(traj.x[0, 0, 0])


def filterpy_kf(x0):
    """An independent Kalman filter (filterpy), started at the stationary covariance."""
    kf = KalmanFilter(dim_x=1, dim_z=1, dim_u=1)
    kf.F, kf.B, kf.H, kf.Q, kf.R = PLANT.A, PLANT.B, PLANT.C, PLANT.Q, PLANT.R
    kf.x, kf.P = np.array([[x0]]), stationary_kalman(PLANT).P_filt.copy()
    return kf


def filterpy_stationary_stream(y, u, x0):
    """Nominal filter: NIS and log-likelihoods of steps 1 ... T - 1."""
    kf = filterpy_kf(x0)
    innov, loglik = [], []
    for t in range(1, len(y)):
        kf.predict(u=np.array([[u[t - 1]]]))
        kf.update(np.array([[y[t]]]))
        innov.append(kf.y[0, 0] ** 2 / kf.S[0, 0])
        loglik.append(kf.log_likelihood)
    return np.array(innov), np.array(loglik)


def shifted_logliks(y, u, x0, d):
    """Filter d by hand: reads y_t as the measurement of x_{t-d}, so its k-th update (k = 1, 2, ...) predicts
    with u_{k-1} and updates with y_{k+d}. Returns log N(e_d(t); 0, S) per step t (NaN while t <= d)."""
    kf, out = filterpy_kf(x0), np.full(len(y), np.nan)
    for t in range(d + 1, len(y)):
        kf.predict(u=np.array([[u[t - d - 1]]]))
        kf.update(np.array([[y[t]]]))
        out[t] = kf.log_likelihood
    return out


@pytest.mark.parametrize("backend", BACKENDS)
def test_chi_square_and_cusum_statistics_match_an_independent_filter(attacked, backend):
    y, u, x0 = attacked.y[0, :, 0], attacked.u[0, :, 0], attacked.x[0, 0, 0]
    nis, _ = filterpy_stationary_stream(y, u, x0)
    nis = np.concatenate([[0.0], nis])
    chi = ChiSquareDetector(PLANT, window=7, backend=backend).run(attacked.u[:1], attacked.y[:1], x0=x0)
    expected = np.array([nis[max(0, t - 6): t + 1].sum() for t in range(len(y))])
    np.testing.assert_allclose(chi.statistic[0], expected, rtol=1e-9)
    cusum = CUSUMDetector(PLANT, drift=0.5, threshold=30.0, backend=backend).run(attacked.u[:1], attacked.y[:1],
                                                                                  x0=x0)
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


@pytest.mark.parametrize("backend", BACKENDS)
def test_glr_is_the_max_over_delays_cusum_of_shifted_filters(short, backend):
    u, y, x0 = short
    n = 3
    ll = [shifted_logliks(y, u, x0, d) for d in range(n + 1)]
    g, expected = np.zeros(n), [0.0]
    for t in range(1, len(y)):
        for d in range(1, n + 1):
            llr = 0.0 if np.isnan(ll[d][t]) else ll[d][t] - ll[0][t]  # log N(e_d) - log N(e_0)
            g[d - 1] = max(0.0, g[d - 1] + llr)
        expected.append(g.max())
    det = GLRDelayDetector(PLANT, max_delay=n, threshold=5.0, backend=backend)
    res = det.run(u[None], y[None], x0=x0)
    np.testing.assert_allclose(res.statistic[0], expected, rtol=1e-8, atol=1e-9)
    np.testing.assert_array_equal(res.alarm, res.statistic >= 5.0)
    assert res.statistic[0, 59] < 5.0 < res.statistic[0, 75]  # onset at step 60


@pytest.mark.parametrize("backend", BACKENDS)
def test_shiryaev_is_the_textbook_recursion_with_per_delay_odds(short, backend):
    u, y, x0 = short
    n, rho = 2, 0.01
    ll = [shifted_logliks(y, u, x0, d) for d in range(n + 1)]
    odds, expected = np.zeros(n), [1.0]
    for t in range(1, len(y)):
        for d in range(1, n + 1):
            lam = 1.0 if np.isnan(ll[d][t]) else np.exp(ll[d][t] - ll[0][t])  # Lambda_d(t)
            odds[d - 1] = (odds[d - 1] + rho / n) / (1 - rho) * lam  # o_d <- (o_d + rho/N) / (1 - rho) Lambda_d
        expected.append(1.0 / (1.0 + odds.sum()))  # P(no change) = 1 / (1 + sum_d o_d)
    det = ShiryaevDelayDetector(PLANT, max_delay=n, rho=rho, threshold=0.5, backend=backend)
    res = det.run(u[None], y[None], x0=x0)
    np.testing.assert_allclose(res.statistic[0], expected, rtol=1e-7, atol=1e-300)
    np.testing.assert_array_equal(res.alarm, res.statistic <= 0.5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_multiple_hypothesis_restarts_every_hypothesis_from_the_nominal_filter(short, backend):
    u, y, x0 = short
    n, pi0 = 3, 0.8
    st = stationary_kalman(PLANT)
    kf, x_hat = filterpy_kf(x0), [x0]  # nominal filtered estimates x^0_t
    for t in range(1, len(y)):
        kf.predict(u=np.array([[u[t - 1]]]))
        kf.update(np.array([[y[t]]]))
        x_hat.append(kf.x[0, 0])
    a, b, c, s = PLANT.A[0, 0], PLANT.B[0, 0], PLANT.C[0, 0], st.S[0, 0]
    expected = [pi0]
    for t in range(1, len(y)):
        # hypothesis d: y_t measures x_{t-d}, predicted from the nominal estimate of x_{t-d-1}
        lik = [scipy.stats.norm.pdf(y[t], c * (a * x_hat[t - d - 1] + b * u[t - d - 1]), np.sqrt(s))
               if t >= d + 1 else None for d in range(n + 1)]
        lik = [lik[0] if v is None else v for v in lik]  # not yet scorable: no evidence
        expected.append(pi0 * lik[0] / (pi0 * lik[0] + sum((1 - pi0) / n * v for v in lik[1:])))
    det = MultipleHypothesisDetector(PLANT, max_delay=n, pi0=pi0, threshold=0.3, backend=backend)
    res = det.run(u[None], y[None], x0=x0)
    np.testing.assert_allclose(res.statistic[0], expected, rtol=1e-9, atol=1e-300)
    np.testing.assert_array_equal(res.alarm, res.statistic <= 0.3)


def test_mht_delay_does_not_grow_with_the_onset_time():
    # the statistic has no memory beyond N steps: an onset at 20 s and one at 200 s are detected alike
    # (the accumulating version's delay grew by 0.76 s per second of onset time)
    adds = []
    for seed, onset in ((1, 200), (2, 2000)):
        traj = simulate(PLANT, ProportionalController(), StepDelay(delay=3, start=onset), 200, onset + 300, seed=seed)
        alarm = MultipleHypothesisDetector(PLANT).run(traj.u, traj.y, x0=traj.x[:, 0]).alarm
        first = np.where(alarm.any(axis=1), alarm.argmax(axis=1), alarm.shape[1])
        delay = 0.1 * np.maximum(0, first - onset)  # ADD (Def. 2), censored runs at the horizon
        assert (first < alarm.shape[1]).all()  # nothing censored
        adds.append((delay.mean(), delay.std(ddof=1) / np.sqrt(delay.size)))
    (a1, se1), (a2, se2) = adds
    assert abs(a1 - a2) < 4 * np.hypot(se1, se2), adds
    assert a2 < 5.0


def test_shiryaev_is_numerically_stable_over_a_million_steps():
    n_steps, onset = 10**6, 600_000
    traj = simulate(PLANT, ProportionalController(), StepDelay(delay=4, start=onset), 2, n_steps, seed=7)
    u, y = traj.u[..., 0], traj.y[..., 0]
    det = ShiryaevDelayDetector(PLANT)
    stat = det.run(u, y).statistic
    assert np.isfinite(stat).all() and (stat >= 0).all() and (stat <= 1).all()
    log_odds = det._state[:, 2 * (det.max_delay + 1):]  # log o_d after 10^6 steps: finite, large
    assert np.isfinite(log_odds).all() and (log_odds.max(axis=1) > 1e5).all()
    # after 600 000 steps without attack the statistic still works: mostly near 1, then falls at the onset
    assert (np.median(stat[:, 1000:onset], axis=1) > 0.5).all()
    assert (stat[:, onset - 1000: onset].max(axis=1) > 0.5).all()
    assert (stat[:, onset + 100:] < 1e-3).all() and (stat[:, onset + 1000:] < 1e-100).all()


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_baselines_detect_the_step_attack(cls, attacked):
    res = cls(PLANT).run(attacked.u, attacked.y, x0=attacked.x[:, 0])
    t = np.arange(attacked.n_steps)
    before, after = res.alarm[:, (t > 20) & (t < 600)], res.alarm[:, t >= 600]
    assert after.mean() > 5 * before.mean()
    assert res.alarm[:, 600:700].any(axis=1).mean() >= 0.9  # most runs alarm within 10 s of the onset


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_baselines_streaming_equals_batch_and_reject_nan(cls, backend, attacked):
    det = cls(PLANT, backend=backend)
    batch = det.run(attacked.u[:3, :200], attacked.y[:3, :200])
    det.reset(3)
    stream = np.stack([det.update(None if t == 0 else attacked.u[:3, t - 1], attacked.y[:3, t])[0]
                       for t in range(200)], axis=1)
    np.testing.assert_array_equal(stream, batch.statistic)
    y = attacked.y[:3, :50, 0].copy()
    y[1, 30] = np.nan
    with pytest.raises(ValueError, match="y .*run 1, time 30"):
        det.run(attacked.u[:3, :50, 0], y)
    det.reset(3)
    with pytest.raises(ValueError, match="u_prev is required"):
        det.update(None, attacked.y[:3, 0])
        det.update(None, attacked.y[:3, 1])


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_numpy_reference_works_for_any_plant_dimension(cls, attacked):
    # the car embedded in a 2-state plant with an unobserved, uncontrolled second state: same statistics
    embedded = LinearPlant(A=np.diag([0.99, 0.5]), B=[[1.0], [0.0]], C=[[1.0, 0.0]], Q=np.diag([1.0, 2.0]),
                           R=0.01, dt=0.1)
    u, y, x0 = attacked.u[:3, :300], attacked.y[:3, :300], attacked.x[:3, 0, 0]
    scalar = cls(PLANT).run(u, y, x0=x0).statistic
    wide = cls(embedded, backend="numpy")
    assert wide.backend == "numpy"
    two = wide.run(u, y, x0=np.stack([x0, np.zeros(3)], axis=1)).statistic
    np.testing.assert_allclose(two, scalar, rtol=1e-9, atol=1e-12)
    # two independent cars (n_u = n_y = 2): the log-likelihood ratios of the cars add up
    cars = LinearPlant(A=0.99 * np.eye(2), B=np.eye(2), C=np.eye(2), Q=np.eye(2), R=0.01 * np.eye(2), dt=0.1)
    u2, y2 = np.stack([u[:2, :, 0], u[1:, :, 0]], axis=2), np.stack([y[:2, :, 0], y[1:, :, 0]], axis=2)
    res = cls(cars).run(u2, y2, x0=np.stack([x0[:2], x0[1:]], axis=1))
    assert res.statistic.shape == (2, 300) and np.isfinite(res.statistic).all()
    if cls is ChiSquareDetector:
        single = ChiSquareDetector(PLANT, threshold=1.0).run(u, y, x0=x0).statistic
        np.testing.assert_allclose(res.statistic, single[:2] + single[1:], rtol=1e-9)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: ChiSquareDetector(PLANT, window=0), "window"),
        (lambda: ChiSquareDetector(PLANT, false_alarm_rate=1.0), "false_alarm_rate"),
        (lambda: ChiSquareDetector(PLANT, threshold=np.nan), "threshold"),
        (lambda: CUSUMDetector(PLANT, drift=-1.0), "drift"),
        (lambda: CUSUMDetector(PLANT, threshold=0.0), "threshold"),
        (lambda: MultipleHypothesisDetector(PLANT, pi0=1.0), "pi0"),
        (lambda: MultipleHypothesisDetector(PLANT, threshold=1.5), "threshold"),
        (lambda: MultipleHypothesisDetector(PLANT, max_delay=0), "max_delay"),
        (lambda: ShiryaevDelayDetector(PLANT, rho=0.0), "rho"),
        (lambda: ShiryaevDelayDetector("car"), "plant"),
        (lambda: GLRDelayDetector(PLANT, max_delay=0), "max_delay"),
        (lambda: GLRDelayDetector(PLANT, threshold=-1.0), "threshold"),
        (lambda: GLRDelayDetector(PLANT, backend="cuda"), "backend"),
        (lambda: GLRDelayDetector(LinearPlant(A=np.eye(7), B=np.ones((7, 1)), C=np.eye(7), Q=np.eye(7), R=np.eye(7)),
                                  backend="numba"), "backend"),
    ],
)
def test_baseline_bad_parameters(make, field):
    with pytest.raises(ValueError, match=rf"^{field}"):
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
    for name in ("chi2", "cusum", "mht", "shiryaev", "glr", "sentinel-input", "sentinel-repeat"):
        built = load_detector(name, plant=cruise_control())
        assert type(built) is BUILTIN[name]
        res = built.run(attacked.u[:2, :30], attacked.y[:2, :30])
        assert res.statistic.shape == (2, 30) and np.isfinite(res.statistic).all()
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
