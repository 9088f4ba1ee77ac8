"""Delay-attack testbed: plant, controller, delay channel, adversary schedules, batched simulator, envs.

Importing the package registers the Gymnasium ids ``DelayAttack-v0`` and ``DelayDetect-v0`` (gymnasium
1.x loads no plugins; ``gym.make("delay_env:DelayAttack-v0")`` imports it on the fly).
"""

import gymnasium as _gym

from delay_env.attacks import (
    DelaySample,
    DelaySchedule,
    IntermittentDelay,
    MixtureSchedule,
    NoAttack,
    RampDelay,
    RandomDelay,
    ReplayAttack,
    StepDelay,
)
from delay_env.channel import DelayChannel, delay_measurements
from delay_env.plant import LinearPlant, ProportionalController, cruise_control
from delay_env.random import run_generators
from delay_env.simulate import Trajectories, simulate, simulate_stream

__all__ = [
    "DelayChannel",
    "DelaySample",
    "DelaySchedule",
    "IntermittentDelay",
    "LinearPlant",
    "MixtureSchedule",
    "NoAttack",
    "ProportionalController",
    "RampDelay",
    "RandomDelay",
    "ReplayAttack",
    "StepDelay",
    "Trajectories",
    "cruise_control",
    "delay_measurements",
    "run_generators",
    "simulate",
    "simulate_stream",
]


def _register() -> None:
    for env_id, entry, vector in (
        ("DelayAttack-v0", "delay_env.envs.attack:make_attack_env", "delay_env.envs.attack:DelayAttackVectorEnv"),
        ("DelayDetect-v0", "delay_env.envs.detect:DelayDetectEnv", "delay_env.envs.detect:DelayDetectVectorEnv"),
    ):
        if env_id not in _gym.registry:
            _gym.register(id=env_id, entry_point=entry, vector_entry_point=vector)


_register()
