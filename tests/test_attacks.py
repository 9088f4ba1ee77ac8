import numpy as np
import pytest

from delay_env import (
    IntermittentDelay,
    MixtureSchedule,
    NoAttack,
    ProportionalController,
    RampDelay,
    RandomDelay,
    ReplayAttack,
    StepDelay,
    Trajectories,
    cruise_control,
    delay_measurements,
    run_generators,
    simulate,
    simulate_stream,
)
from delay_env.channel import DelayChannel

N_STEPS = 600
SCHEDULES = [
    StepDelay(delay=3, start=(50, 400)),
    RampDelay(initial=1, final=6, steps_per_increment=20, start=(50, 400)),
    RandomDelay(low=1, high=8, start=(50, 400)),
    RandomDelay(low=2, high=5, switch_prob=0.05, start=(50, 400)),
    IntermittentDelay(delay=9, base_delay=1, on_steps=7, off_steps=13, start=(50, 400)),
    ReplayAttack(window=30, start=(50, 400)),
    MixtureSchedule(components=(NoAttack(), StepDelay(delay=4, start=(50, 400)), RandomDelay(start=100)),
                    weights=(0.3, 0.5, 0.2)),
]


def sample(schedule, n_runs=40, seed=11, first_run=0, n_steps=N_STEPS):
    return schedule.sample(run_generators(seed, n_runs, first_run=first_run), n_steps)


@pytest.mark.parametrize("schedule", SCHEDULES + [NoAttack()], ids=lambda s: type(s).__name__)
def test_assumption_1_and_onset(schedule):
    delay, onset = sample(schedule)
    assert delay.shape == (40, N_STEPS) and delay.dtype == np.int64 and onset.shape == (40,)
    t = np.arange(N_STEPS)[None, :]
    before = t < onset[:, None]
    assert np.all(delay[before] == 0)
    assert np.all(delay[~before] > 0)  # onset == N_STEPS means never attacked
    assert delay.max() <= schedule.max_delay(N_STEPS)


@pytest.mark.parametrize("schedule", SCHEDULES, ids=lambda s: type(s).__name__)
def test_reproducible_whatever_the_run_chunking_and_time_chunking(schedule):
    full = sample(schedule, n_runs=40)
    parts = [sample(schedule, n_runs=n, first_run=f) for f, n in [(0, 7), (7, 20), (27, 13)]]
    np.testing.assert_array_equal(full.delay, np.concatenate([p.delay for p in parts]))
    np.testing.assert_array_equal(full.onset, np.concatenate([p.onset for p in parts]))
    process = schedule.process(run_generators(11, 40), N_STEPS)
    chunks = [process.take(n) for n in (1, 99, 250, 250)]
    np.testing.assert_array_equal(full.delay, np.concatenate(chunks, axis=1))
    assert not np.array_equal(full.delay, sample(schedule, seed=12).delay)


def test_schedule_shapes_in_detail():
    (delay,), (onset,) = sample(StepDelay(delay=3, start=100), n_runs=1)
    assert onset == 100 and delay[99] == 0 and np.all(delay[100:] == 3)
    (ramp,), _ = sample(RampDelay(initial=2, final=4, steps_per_increment=10, start=100), n_runs=1)
    np.testing.assert_array_equal(ramp[[100, 109, 110, 120, 500]], [2, 2, 3, 4, 4])
    (burst,), _ = sample(IntermittentDelay(delay=9, base_delay=1, on_steps=3, off_steps=2, start=100), n_runs=1)
    np.testing.assert_array_equal(burst[100:108], [9, 9, 9, 1, 1, 9, 9, 9])
    (replay,), _ = sample(ReplayAttack(window=5, start=100), n_runs=1)
    np.testing.assert_array_equal(replay[100:111], [5, 5, 5, 5, 5, 10, 10, 10, 10, 10, 15])
    # replay means: measurements after the onset loop over the recorded window
    y_true = np.arange(N_STEPS, dtype=float)[None, :]
    y = delay_measurements(y_true, replay[None, :])
    np.testing.assert_array_equal(y[0, 100:112], [95, 96, 97, 98, 99] * 2 + [95, 96])
    (markov,), _ = sample(RandomDelay(low=1, high=9, switch_prob=0.02, start=100), n_runs=1)
    changes = np.count_nonzero(np.diff(markov[100:]))
    assert changes < 0.06 * 500  # held between rare switches (expected ~ 0.02 * 8/9 * 500 = 9)
    iid = sample(RandomDelay(low=1, high=4, start=0), n_runs=200).delay
    np.testing.assert_allclose(np.bincount(iid.ravel(), minlength=5)[1:] / iid.size, 0.25, atol=0.01)


def test_uniform_onset_range_and_mixture_weights():
    onset = sample(StepDelay(delay=1, start=(20, 3020)), n_runs=4000, n_steps=3100).onset
    assert onset.min() >= 20 and onset.max() <= 3020
    assert abs(onset.mean() - 1520) < 4 * 866 / np.sqrt(4000)  # uniform: sd = 3001/sqrt(12)
    mix = MixtureSchedule(components=(NoAttack(), StepDelay(delay=2, start=10)), weights=(1.0, 3.0))
    clean = sample(mix, n_runs=4000).onset == N_STEPS
    assert abs(clean.mean() - 0.25) < 4 * np.sqrt(0.25 * 0.75 / 4000)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: StepDelay(delay=0), "delay"),
        (lambda: StepDelay(delay=-2), "delay"),
        (lambda: StepDelay(delay=1.5), "delay"),
        (lambda: StepDelay(start=-1), "start"),
        (lambda: StepDelay(start=(10, 5)), "start"),
        (lambda: RampDelay(initial=3, final=2), "final"),
        (lambda: RandomDelay(switch_prob=np.nan), "switch_prob"),
        (lambda: RandomDelay(switch_prob=0.0), "switch_prob"),
        (lambda: IntermittentDelay(on_steps=0), "on_steps"),
        (lambda: ReplayAttack(window=10, start=5), "window"),
        (lambda: MixtureSchedule(components=(NoAttack(),), weights=(-1.0,)), "weights"),
        (lambda: MixtureSchedule(components=(NoAttack(),), weights=(1.0, 1.0)), "weights"),
        (lambda: sample(StepDelay(start=N_STEPS)), "beyond the horizon"),
    ],
)
def test_schedules_reject_bad_parameters(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_channel_delays_by_exactly_delta():
    rng = np.random.default_rng(0)
    y_true = rng.standard_normal((5, 300, 2))
    delay = rng.integers(0, 40, size=(5, 300))
    y = delay_measurements(y_true, delay)
    for r in range(5):
        for t in range(300):
            np.testing.assert_array_equal(y[r, t], y_true[r, max(t - delay[r, t], 0)])
    channel = DelayChannel(5, 2, capacity=39)
    streamed = np.stack([channel.push(y_true[:, t], delay[:, t]) for t in range(300)], axis=1)
    np.testing.assert_array_equal(streamed, y)
    for capacity in (39, 100):  # chunks shorter and longer than the ring buffer
        channel = DelayChannel(5, 2, capacity=capacity)
        bounds = [0, 1, 7, 47, 48, 190, 300]
        chunks = [channel.push_many(y_true[:, a:b], delay[:, a:b]) for a, b in zip(bounds, bounds[1:], strict=False)]
        np.testing.assert_array_equal(np.concatenate(chunks, axis=1), y)


def test_channel_rejects_bad_delays():
    with pytest.raises(ValueError, match="delay must be >= 0"):
        delay_measurements(np.zeros((1, 3)), np.array([[0, -1, 0]]))
    with pytest.raises(ValueError, match="integer"):
        delay_measurements(np.zeros((1, 3)), np.array([[0, 0.5, 0]]))
    channel = DelayChannel(1, 1, capacity=2)
    for _ in range(5):
        channel.push(np.zeros((1, 1)), np.array([0]))
    with pytest.raises(ValueError, match="capacity"):
        channel.push(np.zeros((1, 1)), np.array([3]))


@pytest.mark.parametrize("schedule", [SCHEDULES[0], SCHEDULES[5], SCHEDULES[6]], ids=lambda s: type(s).__name__)
def test_simulate_batch_equals_stream_and_run_chunks(schedule):
    plant, ctrl = cruise_control(), ProportionalController(closed_loop_from=450)
    full = simulate(plant, ctrl, schedule, 12, N_STEPS, seed=5)
    chunks = simulate_stream(plant, ctrl, schedule, 12, N_STEPS, seed=5, chunk_steps=77)
    streamed = Trajectories.concatenate(list(chunks))
    halves = [simulate(plant, ctrl, schedule, 6, N_STEPS, seed=5, first_run=f) for f in (0, 6)]
    reference = simulate(plant, ctrl, schedule, 12, N_STEPS, seed=5, backend="numpy")
    open_fast = simulate(plant, ProportionalController(), schedule, 12, N_STEPS, seed=5)
    open_ref = simulate(plant, ProportionalController(), schedule, 12, N_STEPS, seed=5, backend="numpy")
    for name in ("x", "y_true", "y", "u", "delay"):
        np.testing.assert_array_equal(getattr(full, name), getattr(streamed, name))
        np.testing.assert_array_equal(getattr(full, name), np.concatenate([getattr(h, name) for h in halves]))
        np.testing.assert_array_equal(getattr(full, name), getattr(reference, name))
        np.testing.assert_array_equal(getattr(open_fast, name), getattr(open_ref, name))  # compiled == numpy
    np.testing.assert_array_equal(full.y[..., 0], delay_measurements(full.y_true[..., 0], full.delay))


def test_channel_runs_restart_independently():
    rng = np.random.default_rng(3)
    y_true = rng.standard_normal((2, 120, 1))
    delay = rng.integers(0, 8, size=(2, 120))
    channel = DelayChannel(2, 1, capacity=7)
    out = []
    for t in range(120):
        if t == 50:
            channel.reset_runs(np.array([False, True]))
        out.append(channel.push(y_true[:, t], delay[:, t]))
    out = np.stack(out, axis=1)
    np.testing.assert_array_equal(out[0], delay_measurements(y_true[:1], delay[:1])[0])
    np.testing.assert_array_equal(out[1, :50], delay_measurements(y_true[1:, :50], delay[1:, :50])[0])
    np.testing.assert_array_equal(out[1, 50:], delay_measurements(y_true[1:, 50:], delay[1:, 50:])[0])


def test_channel_push_on_a_subset_of_runs():
    rng = np.random.default_rng(5)
    y_true = rng.standard_normal((3, 60, 1))
    delay = rng.integers(0, 5, size=(3, 60))
    channel = DelayChannel(3, 1, capacity=4)
    out = np.zeros((3, 60, 1))
    clock = [0, 0, 0]
    for step in range(200):
        runs = np.array([r for r in range(3) if (step + r) % (r + 1) == 0 and clock[r] < 60])
        if runs.size == 0:
            continue
        ts = [clock[r] for r in runs]
        out[runs, ts] = channel.push(y_true[runs, ts], delay[runs, ts], runs=runs)
        for r in runs:
            clock[r] += 1
    assert clock == [60, 60, 60]
    np.testing.assert_array_equal(out, delay_measurements(y_true, delay))
