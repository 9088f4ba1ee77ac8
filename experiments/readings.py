"""Readings of the paper's Sec. VI: every point the text leaves open is a parameter here.

The defaults (``READINGS["literal"]``) implement the text as written: proportional gain 1 on the
undelayed measurement, w ~ N(0, 1) and v ~ N(0, 0.01) both in the simulation and in the filter, the
parsimonious Markov model with uniform transitions among delayed modes, p1 = P(no delay | delay), the
filters started at the true state, first IMM update at t = N + 1 (``docs/design.md``), sensor noise delayed
with the signal, the paper's ADD read as Def. 2 and its PFA per episode over 5000 runs. The other entries
change one point each (``python -m experiments.readings_report`` reports what each gives), except
``paper-fit-grid`` and ``paper-fit``, the closest to the paper found by ``python -m experiments.fit_readings``
(the grid's best combination of discrete points; a combination with the driver's gain and the four noise
levels fitted by CMA-ES, the best confirmed at 5000 runs): fitted values, not readings of the text.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from delay_env import LinearPlant, ProportionalController, cruise_control, paper
from detectors import parsimonious_transition_matrix
from detectors.markov import check_p1_pi0, parsimonious_prior
from detectors.registry import load_detector


@dataclass(frozen=True)
class Reading:
    """One interpretation of Sec. VI.

    Parameters
    ----------
    controller_gain : proportional gain of the driver ("directly feeds the error signal": 1).
    controller_measurement : "undelayed" (open loop w.r.t. the attack, the text) or "delayed".
    sim_q, sim_r : noise variances used to simulate (text: w ~ N(0, 1), v ~ N(0, 0.01)).
    filter_q, filter_r : noise variances assumed by the Kalman filters (text: the same).
    delayed_modes : Markov model among delayed modes: "uniform" (Sec. IV-A: "changes between delay modes
        with uniform probability") or "sticky" (a delayed mode stays itself or returns to 0).
    p1_meaning : "return" (text: p1 = P(delta_t = 0 | delta_{t-1} > 0)) or "stay" (p1 read as the
        probability of staying delayed, i.e. the text's p1 is 1 - p1).
    initial_estimate : "true" (text: "the initial estimates are the true state") or "least_squares".
    alarm_from_s : alarms before this time are ignored (0: alarms count from the first IMM update).
    post_attack_s : simulated seconds after the latest possible onset (not stated in the text).
    noise_entry : where the sensor noise enters: "before_channel" (eq. (1): y_t = C x_{t-delta} + v_{t-delta},
        the attacker delays the noisy measurement) or "after_channel" (Fig. 1's block diagram:
        y_{t+1} = C x_{t+1-delta} + v_t, fresh noise each step).

    How the paper's numbers were averaged (they change the comparison with the paper, not the simulation;
    :data:`SCORING_FIELDS`):

    add_convention : "def2" (Def. 2, E[max(0, tau - t*)], false alarms count 0) or "true_detections"
        (E[tau - t* | tau >= t*], the delay of the runs that reach the onset without alarm).
    pfa_convention : "episode" (Def. 3, P(tau < t*)) or "step" (the share of pre-onset steps in alarm).
    paper_runs : Monte Carlo runs behind each of the paper's numbers: 5000 (Sec. VI-C's text) or 500 (Table
        I's caption); sets the paper's own Monte Carlo error in the score.
    """

    controller_gain: float = 1.0
    controller_measurement: str = "undelayed"
    sim_q: float = 1.0
    sim_r: float = 0.01
    filter_q: float = 1.0
    filter_r: float = 0.01
    delayed_modes: str = "uniform"
    p1_meaning: str = "return"
    initial_estimate: str = "true"
    alarm_from_s: float = 0.0
    post_attack_s: float = 200.0
    noise_entry: str = "before_channel"
    add_convention: str = "def2"
    pfa_convention: str = "episode"
    paper_runs: int = 5000

    def __post_init__(self):
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")

    @property
    def noise_after_channel(self) -> bool:
        return self.noise_entry == "after_channel"

    def sim_plant(self) -> LinearPlant:
        return cruise_control(q=self.sim_q, r=self.sim_r)

    def filter_plant(self) -> LinearPlant:
        return cruise_control(q=self.filter_q, r=self.filter_r)

    def controller(self) -> ProportionalController:
        return ProportionalController(gain=self.controller_gain,
                                      closed_loop_from=0 if self.controller_measurement == "delayed" else None)

    def transition(self, max_delay: int, p1: float, pi0: float) -> np.ndarray:
        """The transition matrix this reading gives for the paper's (N, p1, pi0)."""
        p1 = 1.0 - p1 if self.p1_meaning == "stay" else p1
        T = parsimonious_transition_matrix(max_delay, p1, pi0)
        if self.delayed_modes == "sticky":
            T[1:, 1:] = np.eye(max_delay) * (1.0 - p1)
        return T

    def detector(self, max_delay: int = paper.MAX_DELAY, p1: float = paper.P1, pi0: float = paper.PI0,
                 threshold: float = paper.THRESHOLD):
        """The IMM detector under this reading (the paper's defaults), built by the detector factory."""
        if self.p1_meaning == "return" and self.delayed_modes == "uniform" and p1 > 0:
            check_p1_pi0(p1, pi0)
            return load_detector("imm", plant=self.filter_plant(), max_delay=max_delay, p1=p1, pi0=pi0,
                                 threshold=threshold)
        return load_detector("imm", plant=self.filter_plant(), max_delay=max_delay, threshold=threshold, pi0=pi0,
                             transition=self.transition(max_delay, p1, pi0), prior=parsimonious_prior(max_delay, pi0))


#: The allowed values of the reading's discrete points (the first is the literal reading's).
CHOICES: dict[str, tuple] = {
    "controller_measurement": ("undelayed", "delayed"), "delayed_modes": ("uniform", "sticky"),
    "p1_meaning": ("return", "stay"), "initial_estimate": ("true", "least_squares"),
    "noise_entry": ("before_channel", "after_channel"), "add_convention": ("def2", "true_detections"),
    "pfa_convention": ("episode", "step"), "paper_runs": (5000, 500),
}
#: The points that change how our numbers are compared with the paper's, not the simulation.
SCORING_FIELDS = ("add_convention", "pfa_convention", "paper_runs")

READINGS: dict[str, Reading] = {
    "literal": Reading(),
    "sticky-delays": Reading(delayed_modes="sticky"),
    "p1-stay": Reading(p1_meaning="stay"),
    "gain-0.1": Reading(controller_gain=0.1),
    "r-as-std": Reading(sim_r=1e-4, filter_r=1e-4),
    "sim-r-std": Reading(sim_r=1e-4),
    "filter-q-10": Reading(filter_q=10.0),
    "least-squares-x0": Reading(initial_estimate="least_squares"),
    "burn-in-10s": Reading(alarm_from_s=10.0),
    "closed-loop": Reading(controller_measurement="delayed"),
    # the closest to the paper found by `python -m experiments.fit_readings` (not the text): the grid's best
    # combination of discrete points, and the best confirmed point of the optimiser (docs/reproduction.md)
    "paper-fit-grid": Reading(controller_measurement="delayed", delayed_modes="sticky", filter_q=10.0, sim_r=1e-4,
                              alarm_from_s=10.0),
    "paper-fit": Reading(controller_measurement="delayed", delayed_modes="sticky", controller_gain=0.6387,
                         sim_q=0.27, sim_r=1.038e-05, filter_q=1.017, filter_r=0.0003045),
}


def reading_from_name(name: str, **overrides) -> Reading:
    if name not in READINGS:
        raise ValueError(f"reading must be one of {sorted(READINGS)}, got {name!r}")
    return replace(READINGS[name], **overrides)
