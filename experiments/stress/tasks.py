"""Units of stress-test work (cached, run on isolated worker processes like the board's chunks).

- :class:`CalibrationTask`: a detector's calibrated threshold for a stress episode of one family and
  objective, from each no-attack run's largest alarm score over the first ``horizon`` steps: the most
  permissive level whose false-alarm probability per episode is within the budget with 95 % confidence
  (:mod:`experiments.board.calibration`). The runs: for the delay objective the board's calibration scenario
  of the loop (open loop, its own seed); for the damage objective no-attack episodes of the setting itself
  (seeds from :data:`CALIBRATION_SEED`), whose controller takes over at a step drawn from
  :data:`experiments.stress.setting.CLOSING` like the attacked episodes' (stress version 1 used the board's
  closed-loop calibration runs, closing at 10 s, and left three detectors above the budget in the episodes).
- :class:`AttackTask`: one member of the attacker suite against a detector at that threshold: scripted
  schedules (with the random floor and the white-box greedy attacker), CMA-ES search, or a learned attacker
  for one seed; each scored on selection episodes (to choose among snapshots and attackers) and on disjoint
  evaluation episodes (what is reported), both with common random numbers.

Neither raises for a detector's or an attacker's fault: the result has ``status = "failed"`` and the error.
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass

from delay_env.plant import FAMILIES
from delay_env.population import POPULATIONS
from experiments.board import calibration as cal
from experiments.board.suite import CALIBRATION, FAMILY_VERSIONS, Scenario, family_suite
from experiments.board.work import detector_identity, failure, numbers_identity, probe, run_task
from experiments.stress.setting import Setting
from experiments.stress.stealth import NoAttack, clean_maxima, episode_scores, rollout, summarise

#: Bump when the layout of a cached result changes.
RESULT_FORMAT = 1
#: First seeds of the episode sets (disjoint from each other and from every training seed, which are below
#: 10 000 000): evaluation (reported), selection (choosing snapshots and the strongest attacker), search,
#: calibration (the damage objective's no-attack episodes).
EVAL_SEED, SELECTION_SEED, SEARCH_SEED, CALIBRATION_SEED = 10_000_000, 20_000_000, 30_000_000, 40_000_000
#: Steps the second white-box greedy attacker checks ahead (1 is myopic; 5 measured best of 1, 5, 20
#: against the IMM; 20 is too cautious).
LOOKAHEAD = 5
#: Training episodes of CMA-ES (fewer than the evaluation's: each generation scores 8 schedules on them).
SEARCH_EPISODES = 128
SUITE = ("scripted", "cma-es", "ppo", "recurrent-ppo", "ppo-whitebox")
WHITE_BOX = {"ppo-whitebox": True, "white-box greedy": True}


#: Version of the stress test's numbers per objective: its attackers, episodes, calibration, scoring and
#: training (``experiments/stress/``, ``agents/policies.py``); bump an objective's when its numbers change.
#: Damage 2: calibrated on the setting's own no-attack episodes (their closing law), not on closing at 10 s.
STRESS_VERSIONS = {"delay": 1, "damage": 2}


@functools.cache
def stress_identity(detector: str, family: str = "realistic", objective: str | None = None) -> dict:
    """Everything besides a task's own fields that decides a detector's stress numbers, declared: the stress
    version (of ``objective``; every objective's when None), board, suite, families' and physics' versions,
    the installed numerical packages and the detector's :func:`~experiments.board.work.detector_identity`.
    An objective's keys every task of it; the all-objectives one is recorded per detector in
    ``stress_test.json`` (its ``meta.versions``), whose rows are fresh while it is unchanged. An attacked
    population (``family``) adds its own version to the loop families'."""
    families = {family: FAMILY_VERSIONS[family] for family in FAMILIES}  # the loop families it attacks
    if family in POPULATIONS:
        families[family] = FAMILY_VERSIONS[family]
    stress = dict(STRESS_VERSIONS) if objective is None else STRESS_VERSIONS[objective]
    return {"stress": stress, **numbers_identity(), "families": families, "detector": detector_identity(detector)}


@dataclass(frozen=True)
class CalibrationTask:
    detector: str
    family: str
    objective: str
    horizon: int
    fa_budget: float
    runs: int

    def key(self) -> dict:
        return {"format": RESULT_FORMAT, "identity": stress_identity(self.detector, self.family, self.objective),
                **asdict(self)}

    @property
    def cache_name(self) -> str:
        return f"calibration-{self.detector.replace(':', '_')}-{self.family}-{self.objective}"

    @property
    def label(self) -> str:
        return f"calibration of {self.detector} ({self.family}, {self.objective})"


def run_calibration(task: CalibrationTask) -> dict:
    """The calibrated threshold (see the module docstring), or the failure."""
    from experiments.board.work import Task

    probed = probe((task.detector, "{}"))
    if probed["status"] != "ok":
        return probed
    low = probed["alarm_on_low"]
    if task.objective == "damage":
        try:
            maxima = clean_maxima(Setting(task.family, "damage", horizon=task.horizon), task.detector,
                                  range(CALIBRATION_SEED, CALIBRATION_SEED + task.runs), alarm_on_low=low)
        except Exception as err:  # noqa: BLE001 - a broken detector is reported, the others go on
            return failure(err)
    else:
        scenario = calibration_setting_scenario(task.family)
        if task.horizon > scenario.n_steps:
            return failure(f"horizon {task.horizon} exceeds the calibration runs' {scenario.n_steps} steps")
        records = []
        for first in range(0, task.runs, 500):
            done = run_task(Task(task.detector, "{}", scenario, first, min(500, task.runs - first),
                                 (probed["threshold"],), probed["source"]))
            if done["status"] != "ok":
                return done
            records += done["pre_records"]
        maxima = cal.window_maxima(records, task.horizon)
    c = cal.calibrate(maxima, task.fa_budget)
    return {"status": "ok", "error": None, "threshold": -c.level if low else c.level, "alarm_on_low": low,
            "default_threshold": probed["threshold"], "allowed": c.allowed, "runs": c.runs, "upper": c.upper,
            "feasible": c.feasible}


def calibration_setting_scenario(family: str) -> Scenario:
    """The board's open-loop calibration scenario of ``family``: the delay objective's calibration runs."""
    return next(s for s in family_suite(family) if s.name == CALIBRATION)


@dataclass(frozen=True)
class AttackTask:
    """``attacker`` (one of :data:`SUITE`) against ``detector`` at ``threshold`` in ``setting``.

    ``budget``: training steps of a learned attacker, generations of CMA-ES (unused for "scripted");
    ``episodes``: evaluation and selection episodes each; ``seed``: the attacker's seed."""

    detector: str
    setting: Setting
    attacker: str
    seed: int
    threshold: float
    alarm_on_low: bool
    budget: int
    episodes: int

    def key(self) -> dict:
        fields = asdict(self)
        fields["setting"] = asdict(self.setting)
        identity = stress_identity(self.detector, self.setting.family, self.setting.objective)
        return {"format": RESULT_FORMAT, "identity": identity, **fields}

    @property
    def cache_name(self) -> str:
        s = self.setting
        return f"{self.attacker}-{self.detector.replace(':', '_')}-{s.family}-{s.objective}-max{s.max_attack_delay}"

    @property
    def label(self) -> str:
        return f"{self.attacker} (seed {self.seed}) vs {self.detector}, {self.setting.objective}"


class _Scorer:
    """Scores attackers of a task on its selection and evaluation episodes (no-attack arms computed once)."""

    def __init__(self, task: AttackTask) -> None:
        self.task = task
        self.clean = {name: rollout(NoAttack(), task.setting, task.detector, task.threshold,
                                    range(first, first + task.episodes))
                      for name, first in (("selection", SELECTION_SEED), ("evaluation", EVAL_SEED))}

    def score(self, policy, *, white_box_obs: bool = False) -> dict:
        t = self.task
        out = {}
        for name, first in (("selection", SELECTION_SEED), ("evaluation", EVAL_SEED)):
            attacked = rollout(policy, t.setting, t.detector, t.threshold, range(first, first + t.episodes),
                               observe_statistic=white_box_obs)
            out[name] = summarise(attacked, self.clean[name], t.setting).as_dict()
        out["scores"] = episode_scores(attacked, self.clean["evaluation"], t.setting).tolist()
        return out

    def row(self, attacker: str, kind: str, scores: dict, **extra) -> dict:
        t = self.task
        evaluation = scores["evaluation"]
        return {"detector": t.detector, "family": t.setting.family, "threshold": t.threshold,
                "objective": t.setting.objective, "attacker": attacker, "white_box": WHITE_BOX.get(kind, False),
                "stealth": evaluation["stealth"], "stealth_se": evaluation["stealth_se"],
                "episodes": evaluation["episodes"], "seed": t.seed, "kind": kind,
                "max_attack_delay": t.setting.max_attack_delay,
                "selection_stealth": scores["selection"]["stealth"], "scores": scores["scores"],
                **{k: v for k, v in evaluation.items() if k not in ("stealth", "stealth_se", "episodes")}, **extra}


def run_attack(task: AttackTask) -> dict:
    """Rows (one per attacker; a learned one at its best snapshot on the selection episodes) and curves."""
    try:
        return _run_attack(task)
    except Exception as err:  # noqa: BLE001 - a broken detector or attacker is reported, the others go on
        return failure(err)


def _run_attack(task: AttackTask) -> dict:
    from experiments.stress.attackers import GreedyWhiteBox, scripted_suite

    scorer = _Scorer(task)
    s = task.setting
    rows, curve = [], []
    start = time.perf_counter()
    if task.attacker == "scripted":
        attackers = {**scripted_suite(s, task.seed), "white-box greedy": GreedyWhiteBox(s.max_attack_delay),
                     f"white-box greedy, {LOOKAHEAD}-step look-ahead": GreedyWhiteBox(s.max_attack_delay, LOOKAHEAD)}
        for name, policy in attackers.items():
            kind = "white-box greedy" if name.startswith("white-box") else "scripted"
            rows.append(scorer.row(name, kind, scorer.score(policy)))
    elif task.attacker == "cma-es":
        from experiments.stress.search import search_schedule

        policy, curve = search_schedule(s, task.detector, task.threshold, seed=task.seed, generations=task.budget,
                                        popsize=8, episodes=min(SEARCH_EPISODES, task.episodes),
                                        first_seed=SEARCH_SEED + 10_000 * task.seed)
        seconds = time.perf_counter() - start
        rows.append(scorer.row("CMA-ES schedule", "cma-es", scorer.score(policy), train_s=seconds,
                               steps=curve[-1]["steps"], description=policy.describe()))
    else:
        from experiments.stress.learned import train_attacker

        snapshots, training, seconds = train_attacker(task.attacker, s, task.detector, task.threshold,
                                                      task.alarm_on_low, timesteps=task.budget, seed=task.seed)
        white_box = task.attacker == "ppo-whitebox"
        scored = [(steps, scorer.score(policy, white_box_obs=white_box)) for steps, policy in snapshots]
        curve = [{"steps": steps, "selection": sc["selection"]["stealth"], "stealth": sc["evaluation"]["stealth"],
                  "stealth_se": sc["evaluation"]["stealth_se"]} for steps, sc in scored]
        steps, best = max(scored, key=lambda item: item[1]["selection"]["stealth"])
        rows.append(scorer.row(task.attacker, task.attacker, best, train_s=seconds, steps=steps,
                               training_curve=training))
    return {"status": "ok", "error": None, "rows": rows, "curve": curve,
            "seconds": time.perf_counter() - start}

