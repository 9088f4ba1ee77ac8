"""Delay-attack testbed: plant, controller, delay channel, adversary schedules and batched simulator."""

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
