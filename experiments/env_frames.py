"""The environments' pictures for the docs: one episode of each, rendered at its end.

    python -m experiments.env_frames [--out docs/figures/environments] [--seed 0]

``DelayAttack-v0`` on a loop of the ranking population (``family="population"``) with the ``shiryaev``
detector at its default threshold; the attacker injects a 0.5 s delay from 30 s on (a scripted step,
:class:`agents.policies.ScriptedAttacker`). ``DelayDetect-v0`` with the IMM statistic appended
(:class:`delay_env.envs.DetectorObservation`) and the paper's threshold rule as the policy
(:class:`delay_env.envs.ThresholdPolicy`). Prints each episode's outcome and writes ``delay_attack.png`` and
``delay_detect.png`` into ``--out``.
"""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import delay_env  # noqa: F401  (registers the ids)
from agents.policies import ScriptedAttacker
from delay_env import StepDelay
from delay_env.arguments import command_parser, non_negative_int, provenance, run_command
from delay_env.envs import DetectorObservation, ThresholdPolicy

HORIZON = 600  # 60 s
ONSET, DELAY = 300, 5  # 0.5 s from 30 s


def save_frame(frame: np.ndarray, path: Path) -> None:
    from delay_env.plotting import pyplot

    plt = pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, frame)


def attack_episode(seed: int, out: Path) -> str:
    env = gym.make("DelayAttack-v0", family="population", detector="shiryaev", horizon=HORIZON,
                   render_mode="rgb_array")
    attacker = ScriptedAttacker(StepDelay(delay=DELAY, start=ONSET), horizon=HORIZON, seed=seed)
    obs, info = env.reset(seed=seed)
    loop = info["loop"]
    total, done = 0.0, False
    while not done:
        action, _ = attacker.predict(obs)
        obs, reward, terminated, truncated, info = env.step(int(action))
        total += float(reward)
        done = terminated or truncated
    save_frame(env.render(), out / "delay_attack.png")
    outcome = ("undetected" if info["detection_step"] is None or info["detection_step"] < 0
               else f"alarm {info['detection_delay']:.1f} s after the onset")
    factors = ", ".join(f"{k} {v:.3g}" for k, v in loop.items() if isinstance(v, float))
    return f"DelayAttack-v0 (the drawn loop's factors on the nominal one: {factors}): {outcome}; return {total:.1f}"


def detect_episode(seed: int, out: Path) -> str:
    env = DetectorObservation(gym.make("DelayDetect-v0", render_mode="rgb_array"), "imm")
    policy = ThresholdPolicy(0.4)
    obs, _ = env.reset(seed=seed)
    total, done, steps = 0.0, False, 0
    while not done:
        obs, reward, terminated, truncated, info = env.step(int(policy(obs)))
        total += float(reward)
        steps += 1
        done = terminated or truncated
    save_frame(env.render(), out / "delay_detect.png")
    what = "a false alarm" if info.get("false_alarm") else "the episode's end"
    return f"DelayDetect-v0 with the IMM rule: {what} after {steps} steps, return {total:.2f}"


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.env_frames")
    parser.add_argument("--out", type=Path, default=Path("docs/figures/environments"), help="output folder")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed of both episodes")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    print(attack_episode(args.seed, args.out))
    print(detect_episode(args.seed, args.out))
    print(f"wrote {args.out}/delay_attack.png and delay_detect.png in {time.perf_counter() - start:.1f} s")
    print("command: " + provenance("experiments.env_frames", argv))


if __name__ == "__main__":
    run_command(main)
