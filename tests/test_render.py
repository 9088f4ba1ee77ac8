"""Rendering of the envs: rgb_array frames, human mode, RecordVideo, env checkers with a render mode."""

import os
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import delay_env  # noqa: F401  (registers the ids)
from delay_env import StepDelay
from delay_env.envs import (
    DelayAttackEnv,
    DelayAttackVectorEnv,
    DelayDetectEnv,
    DelayDetectVectorEnv,
    DetectorObservation,
    DetectorWrapper,
)
from delay_env.envs.rendering import FRAME_SIZE
from delay_env.envs.sb3 import SB3VecEnv

ROOT = Path(__file__).resolve().parents[1]

SHAPE = (FRAME_SIZE[1], FRAME_SIZE[0], 3)
STAT_GREEN, DELAY_RED = 1, 0  # the dominant channel of matplotlib's C2 (statistic) and C3 (delay, alarms)


def pixels(frame, channel):
    """Number of pixels of ``frame`` left of the legends (x < 78 %) where ``channel`` dominates by > 60."""
    plot = frame[:, : int(0.78 * frame.shape[1])].astype(int)
    others = np.delete(plot, channel, axis=2).max(axis=2)
    return int((plot[:, :, channel] - others > 60).sum())


def no_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    messages = [str(w.message) for w in caught]
    assert not messages, messages


@pytest.fixture
def fake_display(monkeypatch):
    """Pretend matplotlib has an interactive backend; record the window updates (plt.pause) instead."""
    import matplotlib.pyplot as plt

    pauses = []
    monkeypatch.setattr(plt, "get_backend", lambda: "qtagg")
    monkeypatch.setattr(plt, "pause", pauses.append)
    yield pauses
    plt.close("all")


def attack(horizon=50, **kw):
    return gym.make("DelayAttack-v0", render_mode="rgb_array", horizon=horizon, **kw)


SCENARIO = StepDelay(delay=4, start=3)


def detect(horizon=400):
    return DetectorObservation(gym.make("DelayDetect-v0", render_mode="rgb_array", horizon=horizon,
                                        scenario=SCENARIO), "imm")


@pytest.mark.parametrize("make, action, detector", [
    (attack, 4, True),
    (lambda: DelayAttackEnv(horizon=50, render_mode="rgb_array"), 4, False),
    (detect, 0, True),
    (lambda: DelayDetectEnv(horizon=400, scenario=SCENARIO, render_mode="rgb_array"), 0, False),
])
def test_rgb_array_frames_show_the_episode_so_far(make, action, detector):
    env = make()
    env.reset(seed=0)
    first = env.render()
    assert first.shape == SHAPE and first.dtype == np.uint8
    frames = []
    for _ in range(12):
        *_, terminated, truncated, _ = env.step(action)
        frames.append(env.render())
        assert not (terminated or truncated)
    assert all(f.shape == SHAPE and f.dtype == np.uint8 for f in frames)
    assert (frames[-1] != first).mean() > 0.01  # the lines grew
    assert (frames[-1] != frames[-2]).any()  # every step changes the frame
    assert pixels(frames[-1], DELAY_RED) > pixels(first, DELAY_RED) + 50
    # the detector's statistic is drawn where (and only where) a detector runs
    assert (pixels(frames[-1], STAT_GREEN) > 40) == detector
    assert len(env.unwrapped.step_log.rows) == 12
    env.reset(seed=0)
    np.testing.assert_array_equal(env.render(), first)  # a new episode starts an empty plot
    env.close()


def test_render_mode_changes_no_number():
    def rollout(env, actions):
        out = [env.reset(seed=3)[0]]
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(a)
            out += [obs, reward, terminated, truncated, info.get("statistic")]
        return out

    def detect_env(**kw):
        return DetectorObservation(gym.make("DelayDetect-v0", horizon=400, scenario=SCENARIO, **kw))

    for make, actions in [(lambda **kw: gym.make("DelayAttack-v0", horizon=60, **kw), [3] * 40),
                          (detect_env, [0] * 40)]:
        plain, drawn = rollout(make(), actions), rollout(make(render_mode="rgb_array"), actions)
        for a, b in zip(plain, drawn, strict=True):
            np.testing.assert_array_equal(a, b)
    plain, drawn = (DelayAttackVectorEnv(num_envs=2, horizon=30, render_mode=m) for m in (None, "rgb_array"))
    for venv in (plain, drawn):
        venv.reset(seed=1)
    for _ in range(40):
        a, b = plain.step(np.array([1, 3])), drawn.step(np.array([1, 3]))
        for x, y in zip(a[:4], b[:4], strict=True):
            np.testing.assert_array_equal(x, y)


def test_render_mode_none_keeps_no_history_and_renders_nothing():
    env = gym.make("DelayAttack-v0")
    env.reset(seed=0)
    env.step(1)
    assert env.unwrapped.step_log is None and env.get_wrapper_attr("_rows") is None
    with pytest.warns(UserWarning, match="render mode"):
        assert env.unwrapped.render() is None
    venv = DelayAttackVectorEnv(num_envs=2)
    assert venv.step_log is None
    with pytest.warns(UserWarning, match="render mode"):
        assert venv.render() is None


def test_bad_render_mode_raises():
    for make in (lambda: DelayAttackEnv(render_mode="rgb"), lambda: DelayDetectEnv(render_mode="ansi"),
                 lambda: DelayAttackVectorEnv(render_mode="video"), lambda: DelayDetectVectorEnv(render_mode=1)):
        with pytest.raises(ValueError, match="render_mode"):
            make()


def test_vector_render_gives_a_frame_per_sub_env():
    venv = DelayAttackVectorEnv(num_envs=3, horizon=30, render_mode="rgb_array")
    venv.reset(seed=0)
    for _ in range(12):
        venv.step(np.array([0, 2, 5]))
    frames = venv.render()
    assert isinstance(frames, tuple) and len(frames) == 3
    assert all(f.shape == SHAPE and f.dtype == np.uint8 for f in frames)
    assert not np.array_equal(frames[0], frames[2])
    assert pixels(frames[0], STAT_GREEN) > 40  # the vector env's own detector
    # each sub-env's history restarts with its episode (alarms, truncation at 30, next-step autoreset)
    rows, done, restarts = np.full(3, 12), np.zeros(3, dtype=bool), 0
    for _ in range(60):
        *_, terminated, truncated, _ = venv.step(np.array([0, 2, 5]))
        restarts += done.sum()
        rows = np.where(done, 0, rows + 1)
        done = terminated | truncated
        np.testing.assert_array_equal(venv.step_log.length, rows)
    assert restarts >= 4
    detect_venv = DelayDetectVectorEnv(num_envs=2, horizon=400, scenario=SCENARIO, render_mode="rgb_array",
                                       detector_observation="imm")
    detect_venv.reset(seed=0)
    for _ in range(10):
        detect_venv.step(np.array([0, 0]))
    frames = detect_venv.render()
    assert len(frames) == 2 and pixels(frames[1], STAT_GREEN) > 40
    # the SB3 adapter tiles them (2 frames: 2 rows, 1 column)
    sb3 = SB3VecEnv(DelayAttackVectorEnv(num_envs=2, horizon=30, autoreset_mode="same_step",
                                         render_mode="rgb_array"))
    sb3.reset()
    sb3.step(np.array([1, 2]))
    assert sb3.render().shape == (2 * SHAPE[0], SHAPE[1], 3)


def test_human_mode_without_a_display_warns_at_the_first_frame_and_draws_nothing(monkeypatch):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "get_backend", lambda: "agg")
    for make in (lambda: gym.make("DelayAttack-v0", render_mode="human"), lambda: DelayDetectEnv(render_mode="human"),
                 lambda: DelayAttackVectorEnv(render_mode="human")):
        env = make()  # construction needs no display (gymnasium's check_env builds every declared mode)
        with pytest.warns(UserWarning, match="needs a display.*nothing is drawn.*rgb_array"):
            env.reset(seed=0)
            assert env.render() is None
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # one warning, not one per frame
            env.step(np.ones(env.action_space.shape, dtype=np.int64) if env.action_space.shape else 1)
            assert env.render() is None
        assert plt.get_fignums() == []
        env.close()


def test_a_vector_env_of_one_sub_env_logs_and_draws_its_episode():
    venv = DelayAttackVectorEnv(num_envs=1, horizon=50, render_mode="rgb_array")  # its log once had no room
    venv.reset(seed=0)
    for _ in range(3):
        venv.step(np.array([2]))
    assert venv.step_log.series(0)["delay"].tolist() == [2.0, 2.0, 2.0]
    (frame,) = venv.render()  # one frame per sub-env
    assert frame.shape == SHAPE
    venv.close()


def test_check_env_with_default_arguments_passes_without_a_display():
    """gymnasium's check_env builds the env once per declared render mode, "human" included, and renders it."""
    script = ("import gymnasium as gym, delay_env\n"
              "from gymnasium.utils.env_checker import check_env\n"
              "for env_id in ('DelayAttack-v0', 'DelayDetect-v0'):\n"
              "    check_env(gym.make(env_id))\n"
              "print('ok')\n")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")}
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


def test_human_mode_updates_the_window_after_every_reset_and_step(fake_display):
    env = gym.make("DelayAttack-v0", render_mode="human", horizon=50)
    env.reset(seed=0)
    for _ in range(5):
        env.step(2)
    assert len(fake_display) == 6 and fake_display[0] == pytest.approx(0.1)  # once per call at 10 fps
    assert env.render() is None and len(fake_display) == 7  # an explicit render() draws the window too
    plot = env.unwrapped._plot
    assert len(plot._y.get_xdata()) == 5 and len(plot._stat.get_xdata()) == 5  # with the detector's rows
    env.close()
    venv = DelayDetectVectorEnv(num_envs=2, horizon=400, scenario=SCENARIO, render_mode="human")
    venv.reset(seed=0)
    venv.step(np.array([0, 0]))
    assert len(fake_display) == 9


@pytest.mark.parametrize("env_id", ["DelayAttack-v0", "DelayDetect-v0"])
def test_env_checkers_pass_cleanly_with_a_render_mode(env_id, fake_display):
    env = gym.make(env_id, render_mode="rgb_array")
    # gymnasium's full render check: this render mode, then each declared mode made from the spec
    no_warnings(gym_check_env, env.unwrapped)
    env.reset(seed=0)
    env.step(1)
    no_warnings(env_render_passive_checker, env)
    no_warnings(sb3_check_env, gym.make(env_id, render_mode="rgb_array"), warn=True, skip_render_check=False)
    wrapped = DetectorWrapper(DelayAttackEnv(render_mode="rgb_array"), "imm", observe_statistic=True)
    no_warnings(sb3_check_env, wrapped, warn=True, skip_render_check=False)


def test_record_video_of_one_episode(tmp_path):
    pytest.importorskip("moviepy")
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    env = gym.wrappers.RecordVideo(attack(horizon=50, detector="cusum"), str(tmp_path / "videos"),
                                   episode_trigger=lambda episode: episode == 0, disable_logger=True)
    env.reset(seed=0)
    steps = 0
    while True:
        *_, terminated, truncated, _ = env.step(1)
        steps += 1
        if terminated or truncated:
            break
    env.reset()  # the next episode is not recorded
    env.step(1)
    env.close()
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["rl-video-episode-0.mp4"]
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(videos[0]))
    assert frames == steps + 1 and seconds == pytest.approx((steps + 1) / 10)  # reset + every step, 10 fps


def test_pickled_and_collected_frames():
    env = attack(horizon=30)
    env.reset(seed=0)
    env.step(2)
    frame = env.render()
    clone = pickle.loads(pickle.dumps(env))  # the figure is dropped and drawn again
    np.testing.assert_array_equal(clone.render(), frame)
    for e in (env, clone):
        e.step(3)
    np.testing.assert_array_equal(clone.render(), env.render())
    # gym.make adds RenderCollection for "rgb_array_list" (the entry point declares its render modes)
    collected = gym.make("DelayAttack-v0", render_mode="rgb_array_list", horizon=30)
    collected.reset(seed=0)
    collected.step(2)
    frames = collected.render()
    assert isinstance(frames, list) and len(frames) == 2 and frames[1].shape == SHAPE
    np.testing.assert_array_equal(frames[1], frame)


def test_the_statistic_panel_names_only_the_lines_it_draws():
    def legend_entries(env):
        env.reset(seed=0)
        env.step(0)
        env.render()
        legend = env.unwrapped._plot._axes[2].get_legend()
        return [] if legend is None else [t.get_text() for t in legend.get_texts()]

    assert legend_entries(DelayDetectEnv(render_mode="rgb_array")) == ["agent alarm"]  # no detector runs
    assert legend_entries(DetectorObservation(DelayDetectEnv(render_mode="rgb_array"), "imm")) == [
        "statistic", "threshold", "detector alarm", "agent alarm"]
    assert legend_entries(DelayAttackEnv(render_mode="rgb_array")) == []  # bare: "no detector" says it
