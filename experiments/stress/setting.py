"""What a stress test attacks: the environment of one family and objective, at a detector's threshold.

Two objectives, each the attacker's reward in training and its score in evaluation
(:mod:`experiments.stress.stealth`):

- ``"delay"``: the loop stays open (the driver drives, the paper's detection setting); the attack value
  is the injected delay. Score: the time integral of the injected delay before detection, in s^2
  (ceiling ``max_attack_delay dt x horizon dt``, 200 s^2 for 2 s over 100 s).
- ``"damage"``: the cruise controller takes over from the driver at a random step drawn uniformly from
  :data:`CLOSING` per episode, unknown to the attacker (the paper's Fig. 1); the attack value is the
  squared tracking error of the true speed once the loop is closed. Score: the excess squared error over
  the same-noise run without attack, accumulated until detection, in (km/h)^2 s.
"""

from __future__ import annotations

from dataclasses import dataclass

from delay_env.envs import DelayAttackVectorEnv
from delay_env.plant import cruise_control
from delay_env.plants import ENV_FAMILIES

OBJECTIVES = ("delay", "damage")
#: Episode length in steps (100 s of the car).
HORIZON = 1000
#: Range of the step at which the loop closes in the damage objective (10 ... 90 s).
CLOSING = (100, 900)
#: Reward subtracted at the alarm when training (the episode also ends there).
ALARM_PENALTY = 10.0


@dataclass(frozen=True)
class Setting:
    """The attacked loop of a stress test.

    Parameters
    ----------
    family : scenario family of the board ("population" ranks, every episode its own loop; "shifted" beyond
        it; "realistic" the nominal loop; "paper" the literal model).
    objective : one of :data:`OBJECTIVES`.
    max_attack_delay : largest delay the attacker may inject, in steps (0.1 s), >= 1.
    horizon : episode length in steps.
    """

    family: str = "realistic"
    objective: str = "delay"
    max_attack_delay: int = 20
    horizon: int = HORIZON

    def __post_init__(self) -> None:
        if self.family not in ENV_FAMILIES:
            raise ValueError(f"family must be one of {ENV_FAMILIES}, got {self.family!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")

    @property
    def dt(self) -> float:
        return cruise_control().dt

    @property
    def ceiling(self) -> float | None:
        """Largest possible score (delay objective: the largest delay over the whole episode, s^2)."""
        if self.objective == "delay":
            return self.max_attack_delay * self.dt * self.horizon * self.dt
        return None

    def env_kwargs(self) -> dict:
        """DelayAttack-v0 arguments of the setting (without the detector)."""
        return {"family": self.family, "horizon": self.horizon, "max_delay": self.max_attack_delay,
                "reward": self.objective, "closed_loop_from": CLOSING if self.objective == "damage" else None}

    def make_env(self, detector: str | None, threshold: float | None, n_envs: int, *,
                 observe_statistic: bool = False, autoreset_mode: str = "next_step") -> DelayAttackVectorEnv:
        """The native vector env with ``detector`` (None: none) at ``threshold`` (None: its default)."""
        kwargs = {} if threshold is None else {"threshold": float(threshold)}
        return DelayAttackVectorEnv(num_envs=n_envs, detector=detector, detector_kwargs=kwargs,
                                    alarm_penalty=ALARM_PENALTY, observe_statistic=observe_statistic,
                                    autoreset_mode=autoreset_mode, **self.env_kwargs())
