"""Delay-attack testbed: plant, controller, delay channel, adversary schedules, batched simulator, envs.

Importing the package registers the Gymnasium ids ``DelayAttack-v0`` and ``DelayDetect-v0`` (gymnasium
1.x loads no plugins; ``gym.make("delay_env:DelayAttack-v0")`` imports it on the fly). It also asks
multiprocessing's forkserver to import the package, so that the child processes of a ``SubprocVecEnv``
(stable-baselines3's default start method is forkserver) know the bare ids; with the spawn start method
(Windows), use the ``"delay_env:DelayAttack-v0"`` form there.
"""

import gymnasium as _gym

from delay_env._version import __version__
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
from delay_env.plant import HumanDriver, LinearPlant, ProportionalController, cruise_control
from delay_env.plants import PLANTS, PlantModel
from delay_env.random import run_generators
from delay_env.simulate import Trajectories, simulate, simulate_stream

__all__ = [
    "__version__",
    "DelayChannel",
    "DelaySample",
    "DelaySchedule",
    "HumanDriver",
    "IntermittentDelay",
    "LinearPlant",
    "MixtureSchedule",
    "NoAttack",
    "PLANTS",
    "PlantModel",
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


def _preload_in_forkserver() -> None:
    """Add this package to the modules the forkserver imports before it forks workers (if it has not
    started yet), keeping the ones already asked for (default ``["__main__"]``)."""
    import multiprocessing

    if "forkserver" not in multiprocessing.get_all_start_methods():
        return
    from multiprocessing import forkserver

    modules = list(getattr(getattr(forkserver, "_forkserver", None), "_preload_modules", None) or ["__main__"])
    if __name__ not in modules:
        multiprocessing.set_forkserver_preload([*modules, __name__])


def _register() -> None:
    for env_id, entry, vector in (
        ("DelayAttack-v0", "delay_env.envs.attack:make_attack_env", "delay_env.envs.attack:DelayAttackVectorEnv"),
        ("DelayDetect-v0", "delay_env.envs.detect:DelayDetectEnv", "delay_env.envs.detect:DelayDetectVectorEnv"),
    ):
        if env_id not in _gym.registry:
            _gym.register(id=env_id, entry_point=entry, vector_entry_point=vector)


_register()
_preload_in_forkserver()
