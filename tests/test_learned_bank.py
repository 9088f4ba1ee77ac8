"""The learned likelihood-ratio bank (detectors.learned_bank, agents.train_learned_bank)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from delay_env import cruise_control, simulate
from delay_env.attacks import StepDelay
from delay_env.plant import family_loop
from detectors.base import shift_inputs
from detectors.learned_bank import (
    LearnedBankDetector,
    LearnedBankModel,
    bank_kernel,
    closed_log_densities,
    kernel_arguments,
    log_densities,
    observations,
    phi,
    reference_statistic,
    regressors,
)
from experiments.seeds import check_disjoint

CONFIG = {"window": 3, "taus": [5], "max_delay": 3, "ages": 4, "y_scale": 3.0, "u_scale": 2.0, "ref": 60.0}


def _random_model(seed=0, config=CONFIG, features=2, hidden=4, closed=False):
    rng = np.random.default_rng(seed)
    n_x = 2 * config["window"] + 2 * len(config["taus"]) + 1
    n_h = 1 + config["max_delay"] * (config["ages"] + 1)
    root = rng.normal(size=(n_h, 2, 2)) * 0.3
    closed_part = {}
    if closed:
        closed_part = {"closed_heads": rng.normal(size=(n_h, n_x + 1)) * 0.3,
                       "closed_variances": rng.uniform(0.05, 0.5, size=n_h),
                       "input_head": rng.normal(size=n_x) * 0.3, "input_variance": np.array([0.2]),
                       "input_bounds": np.array([-0.3, 0.4])}  # the clip binds on these runs
        config = {**config, "closed_weight": 0.3}
    return LearnedBankModel(
        heads=rng.normal(size=(n_h, n_x + features, 2)) * 0.3,
        covariances=root @ root.transpose(0, 2, 1) + 0.1 * np.eye(2),
        w0=rng.normal(size=(hidden, n_x)), b0=rng.normal(size=hidden), w1=rng.normal(size=(hidden, hidden)),
        b1=rng.normal(size=hidden), w2=rng.normal(size=(features, hidden)), b2=rng.normal(size=features),
        config=dict(config), **closed_part)


def _runs(n_runs=5, n_steps=120, seed=3, onsets=(30, 80)):
    controller, noise_after_channel = family_loop("realistic")
    traj = simulate(cruise_control(), controller, StepDelay(2, onsets), n_runs, n_steps, seed,
                    noise_after_channel=noise_after_channel)
    return traj.u[..., 0], traj.y[..., 0]


def _streamed(detector, u, y):
    """The statistics of ``detector.update`` step by step over the runs (fresh state)."""
    detector.reset(len(y))
    u_prev = shift_inputs(u)
    return np.stack([detector.update(None if t == 0 else u_prev[:, t], y[:, t])[0] for t in range(y.shape[1])], 1)


@pytest.fixture(params=[False, True], ids=["open-loop-only", "with-closed-loop"])
def model_path(tmp_path, request):
    return _random_model(closed=request.param).save(tmp_path / "bank.npz")


def test_streaming_equals_compiled_batch_equals_numpy_reference_and_runs_are_independent(model_path):
    u, y = _runs()
    detector = LearnedBankDetector(model_path)
    batch = detector.run(u, y).statistic
    np.testing.assert_allclose(reference_statistic(detector.model, u, y), batch, rtol=1e-10, atol=1e-10)
    streamed = _streamed(detector, u, y)
    np.testing.assert_allclose(streamed, batch, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(detector.run(u[2:3], y[2:3]).statistic, batch[2:3], rtol=1e-12)
    assert batch.max() > 0  # not vacuous


def test_step_without_the_mlp_equals_the_step_with_it_when_the_heads_do_not_use_it(model_path):
    """The shipped model's heads give the MLP's features weight 0, and the compiled step then skips the MLP:
    bit for bit what the full step gives, and the reference's numbers."""
    model = LearnedBankModel.load(model_path)
    assert kernel_arguments(model)[1]  # the random heads use phi
    model.heads[:, model.n_regressors:] = 0.0
    u, y = _runs()
    arguments = kernel_arguments(model)
    assert not arguments[1]
    obs = observations(y, u, model.config)
    skipped = bank_kernel(obs, np.inf, np.zeros(len(obs), dtype=np.int64), *arguments)
    full = bank_kernel(obs, np.inf, np.zeros(len(obs), dtype=np.int64), arguments[0], True, *arguments[2:])
    np.testing.assert_array_equal(skipped, full)
    np.testing.assert_allclose(skipped, reference_statistic(model, u, y), rtol=1e-10, atol=1e-10)
    assert skipped.max() > 0  # not vacuous
    assert kernel_arguments(LearnedBankDetector().model)[1] is False  # the shipped model takes the short step


def test_statistic_is_the_cusum_bank_of_gaussian_log_likelihood_ratios_written_out(model_path):
    """Page's CUSUM per delay with the age of its last restart and one on the older-onset hypothesis, from
    scipy's Gaussian densities; with a
    closed-loop part, of the two modes' mixture, the closed mode written as ``N(u; clip(c^T x), s) N(y; a^T x +
    b u, sigma^2)``."""
    u, y = _runs(n_runs=1, n_steps=60, onsets=(20, 30))
    model = LearnedBankModel.load(model_path)
    yc = (y[0] - 60.0) / 3.0
    up = np.concatenate([[0.0], u[0, :-1] / 2.0])
    sums, older, ages, expected, windows = np.zeros(3), np.zeros(3), np.zeros(3, int), [], []
    average = np.zeros(2)
    for t in range(60):
        lagged = []
        for k in range(1, 4):
            lagged += [yc[max(t - k, 0)], up[t - k] if t - k >= 0 else 0.0]
        x = np.array([*lagged, *average, 1.0])
        windows.append(x)
        z = np.concatenate([x, phi(model, x)])
        o = np.array([yc[t], up[t]])

        def density(h, x=x, z=z, o=o):
            open_loop = multivariate_normal(z @ model.heads[h], model.covariances[h]).logpdf(o)
            if not model.has_closed_loop:
                return open_loop
            input_mean = np.clip(x @ model.input_head, *model.input_bounds)
            closed = (norm(input_mean, np.sqrt(model.input_variance[0])).logpdf(o[1])
                      + norm(x @ model.closed_heads[h, :-1] + model.closed_heads[h, -1] * o[1],
                             np.sqrt(model.closed_variances[h])).logpdf(o[0]))
            return np.logaddexp(np.log(0.7) + open_loop, np.log(0.3) + closed)

        for d in range(3):
            h = 1 + d * 5 + min(ages[d], 4)
            sums[d] = max(0.0, sums[d] + density(h) - density(0))
            older[d] = max(0.0, older[d] + density(1 + d * 5 + 4) - density(0))  # the older onset, every step
            ages[d] = ages[d] + 1 if sums[d] > 0 else 0
        expected.append(max(sums.max(), older.max()))
        average = 0.8 * average + 0.2 * o
    statistic = LearnedBankDetector(model_path).run(u, y).statistic[0]
    np.testing.assert_allclose(statistic, expected, rtol=1e-9, atol=1e-9)
    assert np.ptp(expected) > 0
    # the training's regressors are the same windows
    np.testing.assert_allclose(regressors(observations(y, u, CONFIG), CONFIG)[0], windows, rtol=1e-12)


def test_regressors_and_densities_match_their_definition(model_path):
    model = LearnedBankModel.load(model_path)
    obs = np.random.default_rng(1).normal(size=(2, 7, 2))
    x = regressors(obs, CONFIG)
    assert x.shape == (2, 7, 9)  # 3 lags of (y, u), one average of each, 1
    np.testing.assert_allclose(x[:, 0, 0], obs[:, 0, 0])  # y before the first step: y_0
    np.testing.assert_allclose(x[:, 0, 1], 0.0)  # u_{-1} = 0
    np.testing.assert_allclose(x[:, 4, 2:4], obs[:, 2])  # lag 2
    z = np.concatenate([x, phi(model, x)], axis=2)
    heads = np.full((2, 7), 3)
    expected = [[multivariate_normal(z[i, t] @ model.heads[3], model.covariances[3]).logpdf(obs[i, t])
                 for t in range(7)] for i in range(2)]
    np.testing.assert_allclose(log_densities(model, z, obs, heads), expected, rtol=1e-10)
    if model.has_closed_loop:
        input_mean = np.clip(x @ model.input_head, *model.input_bounds)
        u_part = norm(input_mean, np.sqrt(model.input_variance[0])).logpdf(obs[..., 1])
        y_part = norm(x @ model.closed_heads[3, :-1] + model.closed_heads[3, -1] * obs[..., 1],
                      np.sqrt(model.closed_variances[3])).logpdf(obs[..., 0])
        np.testing.assert_allclose(closed_log_densities(model, z, obs, heads), u_part + y_part, rtol=1e-10)
        assert np.any(np.abs(x @ model.input_head) > 0.4)  # the clip was exercised


def test_reset_runs_restarts_only_the_selected_runs(model_path):
    u, y = _runs(n_runs=3, n_steps=40, onsets=(10, 30))
    detector = LearnedBankDetector(model_path)
    whole = detector.run(u, y).statistic
    detector.reset(3)
    u_prev = shift_inputs(u)
    for t in range(20):
        detector.update(None if t == 0 else u_prev[:, t], y[:, t])
    detector.reset_runs(np.array([True, False, False]))
    restarted = []
    for t in range(20):
        fresh = np.where(np.arange(3) == 0, y[:, t], y[:, 20 + t])
        step_u = np.where(np.arange(3) == 0, u_prev[:, t], u_prev[:, 20 + t])
        restarted.append(detector.update(step_u, fresh)[0])  # run 0 ignores its u at its first step
    np.testing.assert_allclose(np.array(restarted)[:, 0], whole[0, :20], rtol=1e-10)
    np.testing.assert_allclose(np.array(restarted)[:, 1], whole[1, 20:], rtol=1e-10)


def test_bad_models_and_thresholds_are_refused(tmp_path, model_path):
    with pytest.raises(FileNotFoundError, match="no learned-bank model"):
        LearnedBankDetector(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="threshold"):
        LearnedBankDetector(model_path, threshold=-1.0)
    good = _random_model()
    with pytest.raises(ValueError, match="heads must have shape"):
        LearnedBankModel(**{**good.__dict__, "heads": good.heads[:-1]})
    with pytest.raises(ValueError, match="positive definite"):
        LearnedBankModel(**{**good.__dict__, "covariances": -good.covariances})
    bad = good.heads.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="heads has non-finite"):
        LearnedBankModel(**{**good.__dict__, "heads": bad})
    with pytest.raises(ValueError, match="or none"):
        LearnedBankModel(**{**good.__dict__, "closed_heads": np.zeros((good.heads.shape[0], 10))})
    closed = _random_model(closed=True)
    with pytest.raises(ValueError, match="closed_heads must have shape"):
        LearnedBankModel(**{**closed.__dict__, "closed_heads": closed.closed_heads[:, 1:]})
    with pytest.raises(ValueError, match="must be > 0"):
        LearnedBankModel(**{**closed.__dict__, "input_variance": np.array([0.0])})
    with pytest.raises(ValueError, match="input_bounds must be increasing"):
        LearnedBankModel(**{**closed.__dict__, "input_bounds": np.array([1.0, -1.0])})
    with pytest.raises(ValueError, match="no closed-loop part"):
        LearnedBankModel(**{**good.__dict__, "config": {**good.config, "closed_weight": 0.5}})
    as_lists = LearnedBankModel(**{**closed.__dict__, **{name: getattr(closed, name).tolist() for name in
                                                          ("closed_heads", "closed_variances", "input_bounds")}})
    np.testing.assert_array_equal(as_lists.closed_heads, closed.closed_heads)
    with pytest.raises(ValueError, match="closed_variances must have shape"):
        LearnedBankModel(**{**closed.__dict__, "closed_variances": [1.0]})
    with pytest.raises(ValueError, match="closed_weight must lie in"):
        LearnedBankModel(**{**closed.__dict__, "config": {**closed.config, "closed_weight": 1.0}})
    np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    with pytest.raises(ValueError, match="not a learned-bank model"):
        LearnedBankModel.load(tmp_path / "other.npz")


def test_training_is_deterministic_for_a_seed_and_uses_training_seeds_only():
    pytest.importorskip("torch")
    from agents.train_learned_bank import train

    config = {**CONFIG, "window": 2, "max_delay": 2, "ages": 3}
    first = train(dict(config), seed=1, runs=20, older=5, hidden=3, features=2, iterations=3, batch=64,
                  progress=False)
    second = train(dict(config), seed=1, runs=20, older=5, hidden=3, features=2, iterations=3, batch=64,
                   progress=False)
    for name in ("heads", "covariances", "w0", "w2"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    other = train(dict(config), seed=2, runs=20, older=5, hidden=3, features=2, iterations=3, batch=64,
                  progress=False)
    assert not np.array_equal(first.heads, other.heads)
    check_disjoint(first.config["data_seeds"])
    assert np.isfinite(list(first.config["validation_log_likelihood"].values())).all()


def test_mlp_predictors_are_trained_from_scratch_on_the_mlp_alone_and_deterministically(tmp_path):
    """--predictors mlp: the window's weights are 0, the readouts of the MLP's features carry every open-loop
    mean, the same seed gives the same model, and the detector runs it as the reference does."""
    pytest.importorskip("torch")
    from agents.train_learned_bank import main, train

    config = {**CONFIG, "window": 2, "max_delay": 2, "ages": 3}
    kwargs = {"seed": 1, "runs": 20, "older": 5, "hidden": 3, "features": 2, "iterations": 3, "batch": 64,
              "lr": 1e-2, "predictors": "mlp", "progress": False}
    first, second = train(dict(config), **kwargs), train(dict(config), **kwargs)
    n_x = first.n_regressors
    np.testing.assert_array_equal(first.heads[:, :n_x], 0.0)
    assert np.all(first.heads[:, n_x:] != 0.0)
    assert first.config["predictors"] == "mlp" and first.config["kept"] == "trained"
    for name in ("heads", "covariances", "w0", "w2"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    linear = train(dict(config), **{**kwargs, "predictors": "linear"})
    assert np.any(linear.heads[:, :n_x] != 0.0)  # the default starts from least squares, on the window
    u, y = _runs(n_runs=3, n_steps=60, onsets=(20, 40))
    path = first.save(tmp_path / "mlp.npz")
    np.testing.assert_allclose(LearnedBankDetector(path).run(u, y).statistic,
                               reference_statistic(LearnedBankModel.load(path), u, y), rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="predictors must be one of"):
        train(dict(config), **{**kwargs, "predictors": "gru"})
    with pytest.raises(SystemExit):
        main(["--predictors", "gru", "--out", str(tmp_path / "x.npz")])


def test_saved_model_is_the_least_squares_fit_when_training_does_not_help():
    """lr = 0: the likelihood cannot improve, so the model is the least-squares fit (heads, covariances)."""
    pytest.importorskip("torch")
    from agents.train_learned_bank import hypothesis_steps, least_squares, train

    config = {**CONFIG, "window": 2, "max_delay": 2, "ages": 3}
    model = train(dict(config), seed=1, runs=20, older=5, hidden=3, features=2, iterations=2, batch=64, lr=0.0,
                  progress=False)
    assert model.config["kept"] == "least_squares"
    rows = hypothesis_steps(dict(config), 1, 20, 5, np.random.default_rng(1))
    heads, covariances = least_squares(rows, 1 + 2 * 4)
    np.testing.assert_allclose(model.heads[:, :heads.shape[1]], heads, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(model.heads[:, heads.shape[1]:], 0.0)
    np.testing.assert_allclose(model.covariances, covariances, rtol=1e-4)
    # the closed loop's: the input on the clean closed-loop steps, y on the regressors and the input per
    # hypothesis; ridge regression (1e-6 per row: there u_{t-k} is a function of y_{t-k}, the columns collinear)
    closed_rows = hypothesis_steps(dict(config), 1, 20, 5, np.random.default_rng(1), closed=True)

    def ridge(design, target):
        return np.linalg.solve(design.T @ design + 1e-6 * len(design) * np.eye(design.shape[1]), design.T @ target)

    inputs = np.concatenate([r[1][:, 1] for rows_ in (rows, closed_rows) for r in rows_.values()])
    np.testing.assert_array_equal(model.input_bounds, [inputs.min(), inputs.max()])
    x, o = closed_rows[0][0], closed_rows[0][1]
    inside = (o[:, 1] > inputs.min()) & (o[:, 1] < inputs.max())
    input_head = ridge(x[inside], o[inside, 1])
    np.testing.assert_allclose(model.input_head, input_head, rtol=1e-4, atol=1e-6)
    fitted_variance = np.mean((o[inside, 1] - x[inside] @ input_head) ** 2)
    assert fitted_variance < 1e-6  # the controller's law is exact: the floor holds it up
    assert model.input_variance[0] == model.config["input_variance_floor"] == 1e-6
    for h in (0, 5):
        x, o = closed_rows[h][0], closed_rows[h][1]
        design = np.column_stack([x, o[:, 1]])
        head = ridge(design, o[:, 0])
        np.testing.assert_allclose(model.closed_heads[h], head, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(model.closed_variances[h], np.mean((o[:, 0] - design @ head) ** 2), rtol=1e-3)
    assert model.has_closed_loop and 0 < model.closed_weight < 1


def test_shipped_model_loads_by_name_offline_and_says_how_it_was_trained():
    from delay_env import cruise_control
    from detectors.learned_bank import SHIPPED_MODEL
    from detectors.registry import load_detector

    assert SHIPPED_MODEL.stat().st_size < 600_000  # a few hundred KB
    detector = load_detector("learned-bank", plant=cruise_control())
    assert isinstance(detector, LearnedBankDetector) and detector.model_path == SHIPPED_MODEL
    config = detector.model.config
    assert config["command"].startswith("python -m agents.train_learned_bank")
    assert config["family"] == "realistic" and config["plant"] == repr(cruise_control())
    check_disjoint(config["data_seeds"])
    assert detector.model.has_closed_loop and config["closing_step"] > 0
    u, y = _runs(n_runs=2)
    statistic = detector.run(u, y).statistic
    assert (statistic >= 0).all() and np.isfinite(statistic).all()


def test_shipped_mlp_bank_loads_by_name_and_is_the_mlp_recipe_without_least_squares():
    from delay_env import cruise_control
    from detectors.mlp_bank import SHIPPED_MODEL, TRAINING_COMMAND, MLPBankDetector
    from detectors.registry import load_detector

    assert SHIPPED_MODEL.stat().st_size < 600_000  # a few hundred KB
    detector = load_detector("mlp-bank", plant=cruise_control())
    assert isinstance(detector, MLPBankDetector) and detector.model_path == SHIPPED_MODEL
    config, model = detector.model.config, detector.model
    assert config["command"].startswith(TRAINING_COMMAND) and config["predictors"] == "mlp"
    assert config["kept"] == "trained" and config["family"] == "realistic"
    check_disjoint(config["data_seeds"])
    n_x = model.n_regressors
    assert not model.heads[:, :n_x].any() and model.heads[:, n_x:].all()  # means read out of the MLP alone
    u, y = _runs(n_runs=3)
    batch = detector.run(u, y).statistic
    np.testing.assert_allclose(reference_statistic(model, u, y), batch, rtol=1e-10, atol=1e-10)
    streamed = _streamed(detector, u, y)
    np.testing.assert_allclose(streamed, batch, rtol=1e-10, atol=1e-10)
    assert batch.max() > 0


def test_shipped_model_stays_on_its_open_loop_scale_when_the_loop_closes():
    """Clean closed-loop runs peak below the open-loop calibrated threshold's scale (about 13.7; the model
    fitted on the open loop only peaked at 16 ... 860 on these runs), and a delay there still crosses it."""
    from delay_env.attacks import NoAttack

    controller, noise_after_channel = family_loop("realistic", closed_loop_from=50)
    detector = LearnedBankDetector()
    for schedule, seed in ((NoAttack(), 7), (StepDelay(3, (300, 400)), 8)):
        traj = simulate(cruise_control(), controller, schedule, 20, 600, seed,
                        noise_after_channel=noise_after_channel)
        peaks = detector.run(traj.u[..., 0], traj.y[..., 0]).statistic.max(axis=1)
        if isinstance(schedule, NoAttack):
            assert peaks.max() < 13.0
        else:
            assert np.all(peaks > 20.0)


def test_a_delay_under_way_from_the_first_step_is_detected_in_closed_loop():
    """The stress test's white-box greedy attacker (damage objective, 5-step look-ahead) found that a delay
    held from t = 0 matches only the older-onset hypothesis, so the per-onset sums restart from 0 forever:
    without the older-onset sums these three episodes ran 1000 steps unalarmed at the calibrated threshold
    while the squared speed error reached 11 000 (km/h)^2. With them the alarm comes before the loop closes."""
    from experiments.stress.attackers import GreedyWhiteBox
    from experiments.stress.setting import Setting
    from experiments.stress.stealth import rollout

    seeds = [10_000_163, 10_000_184, 10_000_279]
    episodes = rollout(GreedyWhiteBox(20, lookahead=5), Setting(objective="damage"), "learned-bank", 14.21, seeds)
    assert (episodes.delay[:, 0] == 20).all()  # the attack is under way from the first step
    assert (episodes.alarm < episodes.closes_at).all()
    assert max(episodes.error[i, :episodes.alarm[i]].max() for i in range(len(seeds))) < 100.0


#: The population bank on a closed-loop chunk, its statistic as bytes' digest (run in a subprocess, whose
#: OpenBLAS kernel the environment chooses).
_BANK_DIGEST = """
import hashlib
import numpy as np
from experiments.board.suite import default_suite
from detectors.registry import load_detector
s = next(s for s in default_suite(families=("population",)) if s.name == "closed-loop")
u, y, onset, x0 = s.simulate(0, 8)
stat = load_detector("learned-bank-population", plant=s.plant()).run(u[:, :800], y[:, :800], x0=x0).statistic
blas = np.random.default_rng(0).normal(size=(2000, 53)) @ np.random.default_rng(1).normal(size=53)
print(hashlib.sha256(blas.tobytes()).hexdigest(), hashlib.sha256(stat.tobytes()).hexdigest())
"""


@pytest.mark.slow
def test_the_bank_s_numbers_do_not_depend_on_the_blas_kernel():
    """Two OpenBLAS kernels give a numpy product different bits (so the setting takes effect), and the bank's
    closed-loop statistic the same bits (its version 1, whose step called BLAS, did not: a strict xfail)."""
    import os
    import subprocess
    import sys

    blas, bank = set(), set()
    for core in ("Haswell", "Prescott"):
        env = {**os.environ, "OPENBLAS_CORETYPE": core}
        done = subprocess.run([sys.executable, "-c", _BANK_DIGEST], env=env, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        product, statistic = done.stdout.strip().splitlines()[-1].split()
        blas.add(product)
        bank.add(statistic)
    assert len(blas) == 2, "the two BLAS kernels agree here: the test would prove nothing"
    assert len(bank) == 1, bank
