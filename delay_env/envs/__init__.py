"""Gymnasium environments: DelayAttack-v0 (the attacker is the agent), DelayDetect-v0 (the detector is)."""

from delay_env.envs.attack import DelayAttackEnv, DelayAttackVectorEnv, make_attack_env
from delay_env.envs.detect import (
    DelayDetectEnv,
    DelayDetectVectorEnv,
    DetectorObservation,
    ThresholdPolicy,
    paper_scenario,
)
from delay_env.envs.detection import DetectionTracker, DetectorWrapper

__all__ = [
    "DelayAttackEnv",
    "DelayAttackVectorEnv",
    "DelayDetectEnv",
    "DelayDetectVectorEnv",
    "DetectorObservation",
    "ThresholdPolicy",
    "paper_scenario",
    "DetectionTracker",
    "DetectorWrapper",
    "make_attack_env",
]
