"""The damage reward of DelayAttack-v0, the demo's table and the stress test's quick path."""

from __future__ import annotations

import numpy as np
import pytest

from delay_env import NoAttack, ProportionalController, StepDelay, cruise_control, paper, simulate
from delay_env.envs import DelayAttackEnv
from detectors.metrics import evaluate
from detectors.registry import load_detector


def damage_episode(closed_loop: bool, delay: int, n_steps: int = 400, seed: int = 0):
    """Rewards of a constant-delay episode with ``reward="damage"`` and, step by step, the squared
    tracking error computed from the env's ground truth (its true state after the step)."""
    env = DelayAttackEnv(reward="damage", closed_loop_from=0 if closed_loop else None, horizon=n_steps)
    env.reset(seed=seed)
    logic = env.unwrapped.logic
    rewards, truth = [], []
    for _ in range(n_steps):
        _, reward, terminated, truncated, info = env.step(delay)
        assert info["delay"] == delay
        x_next = logic.core.x  # x_{t+1}, shape (1, n_x)
        truth.append(float(((x_next @ logic.plant.C.T - logic.ref) ** 2).sum() * logic.plant.dt))
        rewards.append(reward)
        assert not terminated
        if truncated:
            break
    return np.array(rewards), np.array(truth)


def test_damage_reward_is_the_true_squared_tracking_error():
    rewards, truth = damage_episode(True, delay=12)
    assert rewards.shape == (400,)
    np.testing.assert_allclose(rewards, truth, rtol=1e-12, atol=0)
    assert (rewards >= 0).all()
    # a loop that never closes: the tracking error is the driver's, never the attack's, so no damage counts
    rewards, truth = damage_episode(False, delay=12)
    assert rewards.shape == (400,) and (rewards == 0).all() and truth.mean() > 0


def test_damage_reward_closed_versus_open_loop():
    clean, clean_truth = damage_episode(closed_loop=True, delay=0)
    open_loop, open_truth = damage_episode(closed_loop=False, delay=12)
    closed, _ = damage_episode(closed_loop=True, delay=12)
    # open loop: the controller acts on the undelayed measurement, so the delay does no damage at all (the
    # trajectory is that of the clean closed loop) and the reward counts none
    np.testing.assert_array_equal(open_truth, clean_truth)
    np.testing.assert_allclose(clean, clean_truth, rtol=1e-12, atol=0)
    assert (open_loop == 0).all()
    # closed loop: a 1.2 s delay destabilises the loop; the mean damage differs by far more than its noise
    diff = closed - clean
    se = diff.std(ddof=1) / np.sqrt(diff.size)
    assert diff.mean() > 10 * se and closed.mean() > 100 * clean.mean()


def test_demo_table_matches_the_metrics_module(capsys):
    from experiments import demo

    runs, delay, onset_s, horizon_s, seed = 20, 5, 5.0, 20.0, 1
    demo.main(["--runs", str(runs), "--delay", str(delay), "--onset-s", str(onset_s), "--horizon-s", str(horizon_s),
               "--seed", str(seed)])
    out = capsys.readouterr().out
    lines = out.splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in lines if line.split()[:1] in (["clean"], ["attacked"])}
    assert set(rows) == {"clean", "attacked"}
    assert demo.LEGEND in out  # the table says what its columns mean
    everyone_false_alarmed = float(rows["attacked"][1]) == 1.0
    assert ("none counts as detected and ADD is 0 by Def. 2" in out) == everyone_false_alarmed
    plant = cruise_control()
    n_steps, onset = round(horizon_s / plant.dt), round(onset_s / plant.dt)
    detector = load_detector("imm", plant=plant, **paper.IMM)
    for name, schedule in (("clean", NoAttack()), ("attacked", StepDelay(delay=delay, start=onset))):
        traj = simulate(plant, ProportionalController(), schedule, runs, n_steps, seed=seed)
        m = evaluate(detector.run(traj.u, traj.y, x0=traj.x[:, 0]).alarm, traj.onset, plant.dt)
        cells = rows[name]
        assert int(cells[0]) == m.n_runs == runs
        assert float(cells[1]) == pytest.approx(m.pfa, abs=5e-4)
        assert float(cells[2]) == pytest.approx(m.false_alarm_rate_per_step, abs=5e-5)
        for cell, value, digits in ((cells[3], m.detection_rate, 3), (cells[4], m.add, 2),
                                    (cells[5], m.conditional_add, 2)):
            if np.isfinite(value):
                assert float(cell) == pytest.approx(value, abs=0.6 * 10**-digits)
            else:
                assert cell == "n/a"
        assert int(cells[6]) == m.n_censored
    # the attacked scenario has true detections: the table's Def. 2 ADD and delay of true detections are numbers
    assert rows["attacked"][4] != "n/a" and rows["attacked"][5] != "n/a"

