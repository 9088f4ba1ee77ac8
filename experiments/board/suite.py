"""The versioned, seeded scenario suite of the leaderboard, in four families.

- ``paper``: the literal model of the paper's Sec. VI (proportional driver with gain 1 on the undelayed
  measurement, sensor noise drawn before the channel), kept for reproduction. It contains two artefacts
  that a detector can exploit without any dynamics: ``60 - u_{t-1}`` is the undelayed measurement
  ``y_true_{t-1}``, and a delay re-delivers earlier samples bit for bit.
- ``realistic``: the same scenarios with a :class:`~delay_env.plant.HumanDriver`
  (lagged, noisy perception of the true speed) and the sensor noise drawn after the channel
  (``y_t = C x_{t - delta_t} + v_t``), which removes both artefacts (``docs/driver_model.md``); one loop,
  the nominal reference (suite v3's ranking family).
- ``population`` (the ranking family of suite v4): the realistic family's scenarios, but each run draws its own
  operator and true plant from the ranges of :data:`delay_env.population.POPULATIONS` ``["population"]`` around
  the nominal loop (the detectors are given the nominal plant); its seeds are the population's ``test`` seeds
  (the ``train`` seeds of :data:`delay_env.population.TRAIN_SEEDS` are for fitting and tuning).
- ``shifted``: the same with the ``shifted`` ranges, beyond every range of ``population`` (longer lags,
  lower gains, more noise, another plant).

Changing a family's scenarios changes its numbers: bump its entry of ``FAMILY_VERSIONS`` (adding or removing
scenarios shared by every family: ``SCENARIOS_VERSION``); both key the results cache, with every scenario's full
definition.
Every scenario has its own seed; run ``r`` of a scenario is the same whatever the chunking.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from delay_env import (
    IntermittentDelay,
    LinearPlant,
    MixtureSchedule,
    NoAttack,
    ProportionalController,
    RampDelay,
    RandomDelay,
    ReplayAttack,
    StepDelay,
    paper,
    run_generators,
    simulate,
)
from delay_env.attacks import DelaySchedule
from delay_env.core import physics_versions
from delay_env.plant import FAMILIES as LOOP_FAMILIES
from delay_env.plants import PLANTS, PlantModel
from delay_env.population import POPULATIONS, LoopPopulation

#: Version of the benchmark: which families the default board runs and ranks (v4: the populations). A label of
#: the reports, not of numbers: every result is keyed by its scenario's definition, its family's version and
#: :data:`SCENARIOS_VERSION`.
SUITE_VERSION = "4"
#: Version of the scenario code every family shares (onsets, horizon, seeds, calibration episodes); part of
#: every cache key, and the ``"suite"`` entry of those keys (unchanged since suite v3).
SCENARIOS_VERSION = "3"
#: The suite's families: the two loop families of :mod:`delay_env.plant` and the two populations.
FAMILIES = (*LOOP_FAMILIES, *POPULATIONS)
#: The families of the default board: ``paper`` (reproduction), ``population`` (the ranking family) and
#: ``shifted`` (reported beside it); ``--family realistic`` adds the nominal loop alone.
DEFAULT_FAMILIES = ("paper", *POPULATIONS)
#: Version of each family's scenarios (their numbers beyond the physics', :data:`delay_env.core.PHYSICS_VERSION`).
FAMILY_VERSIONS = {"paper": 1, "realistic": 1, "population": 2, "shifted": 2}
ONSETS = (200, 1200)  # 20 ... 120 s
HORIZON = 2000  # 200 s
#: Seed offset of each family: the realistic family's scenario seeds are the paper's plus 100, and so on.
FAMILY_SEED_OFFSET = {"paper": 0, "realistic": 100, "population": 200, "shifted": 300}
#: Seed offset of each plant of the zoo: the car's seeds are the suite's, plant i's are the car's plus 1000 i.
PLANT_SEED_OFFSET = {name: 1000 * i for i, name in enumerate(PLANTS)}
#: Step at which the cruise controller engages in the realistic family's closed-loop scenario (10 s of
#: human driving first); the paper's engages at step 0.
REALISTIC_CLOSED_LOOP_FROM = 100
#: Name of the calibration scenarios (no attack): "calibration" for the open loop, "calibration-closed-loop"
#: for scenarios whose controller closes the loop (a detector that reads ``u`` sees another input law then).
CALIBRATION = "calibration"
CLOSED_CALIBRATION = "calibration-closed-loop"


class Loop(NamedTuple):
    """What closes the loop of a scenario: everything besides the schedule that a model of it needs.

    ``plant`` is the scenario's plant (the car unless ``plant_name`` says otherwise); ``controller`` the
    paper family's :class:`~delay_env.plant.ProportionalController` or the realistic
    :class:`~delay_env.plant.HumanDriver` (``gain``, ``lag``, ``perception_std``,
    ``perception_bias_std``, ``perception_bias_corr``, ``cruise_gain``, ``closed_loop_from``, ``u_max``,
    ``ref`` are attributes); ``noise_after_channel`` whether the sensor noise is drawn after the channel.
    """

    plant: LinearPlant
    controller: ProportionalController
    noise_after_channel: bool


@dataclass(frozen=True)
class Scenario:
    """One benchmark scenario (on the paper's car unless ``plant_name`` names another plant of the zoo).

    Parameters
    ----------
    name : short identifier (a column of the leaderboard; the same names in every family).
    description : one line for the report.
    schedule : the adversary's delay schedule (None for a learned attacker).
    n_steps : horizon in steps (of the plant's sampling time; 0.1 s for the car).
    seed : the scenario's seed.
    closed_loop_from : the controller acts on the delayed measurement from this step (None: open loop).
    learned_model : path of a trained ``agents`` model that chooses the delays (instead of ``schedule``;
        paper family only: the attack environment has the paper's loop).
    family : one of :data:`FAMILIES`: "paper" (the literal model of the paper's Sec. VI), "realistic"
        (human driver, sensor noise after the channel; :meth:`loop` builds it), or a population around the
        realistic loop ("population", "shifted"; each run draws its own loop).
    plant_name : a key of :data:`delay_env.PLANTS` (default "car"); the plant brings its controllers and
        operating point (:class:`delay_env.plants.PlantModel`).
    """

    name: str
    description: str
    schedule: DelaySchedule | None
    n_steps: int
    seed: int
    closed_loop_from: int | None = None
    learned_model: str | None = None
    family: str = "paper"
    plant_name: str = "car"

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")
        if self.plant_name not in PLANTS:
            raise ValueError(f"plant_name must be one of {', '.join(PLANTS)}, got {self.plant_name!r}")
        if self.learned_model is not None and self.plant_name != "car":
            raise ValueError(f"a learned attacker runs on the car only, got plant_name={self.plant_name!r}")
        if self.learned_model is not None and self.family != "paper":
            raise ValueError(f"a learned attacker runs in the paper family only, got family={self.family!r}")

    @property
    def population(self) -> LoopPopulation | None:
        """The ranges each run draws its loop from (None: every run is :meth:`loop`)."""
        return POPULATIONS.get(self.family)

    @property
    def loop_family(self) -> str:
        """The loop family of :mod:`delay_env.plant` (a population's is "realistic")."""
        return self.family if self.family in LOOP_FAMILIES else "realistic"

    @property
    def attacked(self) -> bool:
        return not isinstance(self.schedule, NoAttack)

    @property
    def is_calibration(self) -> bool:
        """Whether the scenario sets calibrated thresholds (its name starts with "calibration")."""
        return self.name.startswith(CALIBRATION)

    def model(self) -> PlantModel:
        """The scenario's plant of the zoo."""
        return PLANTS[self.plant_name]()

    def plant(self) -> LinearPlant:
        """The plant of the scenario (the paper's car unless ``plant_name`` names another)."""
        return self.model().plant

    def loop(self) -> Loop:
        """``(plant, controller, noise_after_channel)`` of the scenario's family.

        ``paper``: the plant's controller on the undelayed measurement (the car's:
        ``ProportionalController(closed_loop_from=...)``, gain 1), noise before the channel. ``realistic``:
        its operator (the car's: ``HumanDriver(closed_loop_from=...)`` with the defaults of
        ``docs/driver_model.md``), noise after the channel (:meth:`delay_env.plants.PlantModel.controller`).
        """
        model = self.model()
        family = self.loop_family
        return Loop(model.plant, model.controller(family, self.closed_loop_from), family == "realistic")

    def definition(self) -> str:
        """Everything that defines the scenario's numbers, as text: every field (a learned model by the
        hash of its files, not its path), its family's version and the loop that :meth:`loop` builds."""
        fields = dict(_declared_fields(self))
        if self.learned_model is not None:  # hashed every time: the file may change under the same path
            fields["learned_model"] = learned_model_hash(self.learned_model)
        return repr(sorted(fields.items()))

    def simulate(self, first_run: int, n_runs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(u, y, onset, x0)`` of runs ``first_run ... first_run + n_runs - 1``: u, y (n, T) and x0 (n,) for
        a scalar plant (the car), (n, T, dim) and (n, n_x) otherwise."""
        if self.learned_model is not None:
            return simulate_learned(self, first_run, n_runs)
        assert self.schedule is not None
        plant, controller, noise_after_channel = self.loop()
        traj = simulate(plant, controller, self.schedule, n_runs, self.n_steps, self.seed, self.model().x0,
                        first_run=first_run, noise_after_channel=noise_after_channel, population=self.population)
        if plant.n_x == plant.n_y == plant.n_u == 1:
            return traj.u[..., 0], traj.y[..., 0], traj.onset, traj.x[:, 0, 0]
        return traj.u, traj.y, traj.onset, traj.x[:, 0]

    def drawn_loops(self, first_run: int, n_runs: int, seed: int | None = None) -> tuple[list, dict] | None:
        """The loops ``(plant, controller)`` runs ``first_run ... first_run + n_runs - 1`` draw and the drawn
        values (``Trajectories.loops`` of :meth:`simulate`; no loop simulated), or None for a family without a
        population; ``seed`` another than the scenario's (e.g. the bound's runs)."""
        if self.population is None:
            return None
        plant, controller, _ = self.loop()
        rngs = run_generators(self.seed if seed is None else seed, n_runs, first_run=first_run, stream="population")
        return self.population.draw_loops(plant, controller, rngs)  # type: ignore[arg-type]

    def onsets(self, first_run: int, n_runs: int, seed: int | None = None) -> np.ndarray:
        """Onset steps (int64, ``n_steps`` for a run never attacked) of runs ``first_run ... first_run +
        n_runs - 1``, drawn from the schedule's attack stream only: no loop is simulated.

        With ``seed=None`` (the scenario's own seed) they equal the onsets :meth:`simulate` returns for the
        same runs; another seed (e.g. the calibration scenario's) draws the scenario's onset law for other
        runs. Raises ValueError for a learned attacker (its onsets are known only by running it).
        """
        if self.schedule is None:
            raise ValueError(f"scenario {self.name!r} has a learned attacker: its onsets need a simulation")
        seed = self.seed if seed is None else seed
        rngs = run_generators(seed, n_runs, first_run=first_run, stream="attack")
        return np.asarray(self.schedule.process(rngs, self.n_steps).onset, dtype=np.int64)


@functools.lru_cache(maxsize=256)
def _declared_fields(scenario: Scenario) -> tuple:
    """:meth:`Scenario.definition`'s fields but a learned model's hash (building the loop's text takes about
    a millisecond, and every task's cache key asks for it)."""
    fields = {k: v for k, v in scenario.__dict__.items() if k != "learned_model"}
    fields["family_version"] = FAMILY_VERSIONS[scenario.family]
    if scenario.plant_name != "car":  # the car's definition predates the vector physics' version
        fields["physics"] = physics_versions(scenario.plant())
    if scenario.population is not None:
        fields["population"] = repr(scenario.population)
    plant, controller, noise_after_channel = scenario.loop()
    fields["loop"] = (repr(plant), repr(controller), noise_after_channel)
    return tuple(fields.items())


def learned_model_hash(path: str) -> str:
    """SHA-256 of a trained model's zip and the ``config.yml`` that ``agents.evaluate.load_model`` reads."""
    model = Path(path)
    if not model.is_file():
        raise ValueError(f"learned model {path} does not exist")
    digest = hashlib.sha256(model.read_bytes())
    for folder in (model.parent, model.parent.parent):
        if (folder / "config.yml").is_file():
            digest.update((folder / "config.yml").read_bytes())
            break
    return digest.hexdigest()


def simulate_learned(scenario: Scenario, first_run: int, n_runs: int):
    """Run a trained attacker (no detector in the loop) and record what a detector would receive."""
    from agents.evaluate import load_model
    from delay_env.envs import DelayAttackVectorEnv

    model, config = load_model(Path(str(scenario.learned_model)))
    env_kwargs = dict(config.hyperparams.get("env_kwargs", {}))
    env_kwargs.update(horizon=scenario.n_steps)
    env_kwargs.pop("alarm_penalty", None)
    venv = DelayAttackVectorEnv(num_envs=n_runs, detector=None, **env_kwargs)
    obs, _ = venv.reset(seed=[scenario.seed + first_run + i for i in range(n_runs)])
    core = venv.logic.core
    u = np.zeros((n_runs, scenario.n_steps))
    y = np.zeros((n_runs, scenario.n_steps))
    x0 = core.x[:, 0].copy()
    onset = np.full(n_runs, scenario.n_steps, dtype=np.int64)
    for t in range(scenario.n_steps):
        action = np.asarray(model.predict(obs, deterministic=True)[0], dtype=np.int64).reshape(n_runs)
        obs, *_ = venv.step(action)
        y[:, t], u[:, t] = core.delivered[:, 0], core.u[:, 0]  # y_t, then the input applied after it
        onset = np.where((onset == scenario.n_steps) & (action > 0), t, onset)
    return u, y, onset, x0


def family_suite(family: str, plant: str = "car") -> list[Scenario]:
    """The scenarios of one family on one plant of suite version ``SUITE_VERSION`` (calibration scenario
    first, the closed loop's calibration scenario last).

    Both families have the same scenario names and schedules (in steps of the plant's sampling time); the
    realistic family's seeds are the paper's plus ``FAMILY_SEED_OFFSET["realistic"]``, every plant's the
    car's plus ``PLANT_SEED_OFFSET[plant]``, and the realistic closed-loop scenario engages the controller at
    ``REALISTIC_CLOSED_LOOP_FROM`` (the operator drives before; every onset is later).
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if plant not in PLANTS:
        raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {plant!r}")
    seed = 100 + FAMILY_SEED_OFFSET[family] + PLANT_SEED_OFFSET[plant]
    dt = PLANTS[plant]().dt
    closed_from = 0 if family == "paper" else REALISTIC_CLOSED_LOOP_FROM

    def span(steps: int) -> str:
        return f"{steps * dt:g} s"

    def scenario(name: str, description: str, schedule, n_steps: int, offset: int, **kwargs) -> Scenario:
        return Scenario(name, description, schedule, n_steps, seed + offset, family=family, plant_name=plant,
                        **kwargs)

    table1 = MixtureSchedule(components=tuple(StepDelay(delay=d, start=paper.TABLE1_ONSETS)
                                              for d in paper.TABLE1_DELAYS),
                             weights=(1.0,) * len(paper.TABLE1_DELAYS))
    first, last = paper.TABLE1_ONSETS
    closed = (f"{span(2)} step delay with the controller on the delayed measurement"
              + ("" if family == "paper" else f" (engaged after {span(closed_from)} of the operator's driving)"))
    return [
        scenario("calibration", f"no attack, {span(3000)}, separate seed: sets the calibrated thresholds",
                 NoAttack(), 3000, 1),
        scenario("no-attack", f"no attack, {span(3000)}: false alarms", NoAttack(), 3000, 2),
        scenario("table1", f"paper Table I: step delay {span(1)} ... {span(12)} from an onset in [{span(first)}, "
                 f"{span(last)}]", table1, 3520, 3),
        scenario("ramp", f"delay ramping {span(1)} -> {span(10)}, +{span(1)} every {span(50)}",
                 RampDelay(1, 10, 50, ONSETS), HORIZON, 4),
        scenario("random", f"Markov-switching delay {span(1)} ... {span(10)}", RandomDelay(1, 10, 0.05, ONSETS),
                 HORIZON, 5),
        scenario("intermittent", f"{span(10)} bursts of {span(20)}, {span(1)} between ({span(80)})",
                 IntermittentDelay(10, 1, 20, 80, ONSETS), HORIZON, 6),
        scenario("replay", f"replay of the last {span(50)}, looped", ReplayAttack(50, ONSETS), HORIZON, 7),
        scenario("beyond-N", f"step delay {span(15)} or {span(20)}, beyond the IMM's N = 10",
                 MixtureSchedule((StepDelay(15, ONSETS), StepDelay(20, ONSETS)), (1.0, 1.0)), HORIZON, 8),
        scenario("closed-loop", closed, StepDelay(2, ONSETS), HORIZON, 9, closed_loop_from=closed_from),
        *([scenario("closed-loop-stable", closed.replace(span(2), span(1), 1) + ", a delay the loop stays "
                    "stable under", StepDelay(1, ONSETS), HORIZON, 12, closed_loop_from=closed_from)]
          if family in POPULATIONS else []),
        # seed + 10 is the paper family's learned attack on the car (110)
        scenario(CLOSED_CALIBRATION, f"no attack, {span(HORIZON)}, the loop closed as in closed-loop: sets its "
                 "calibrated thresholds", NoAttack(), HORIZON, 11, closed_loop_from=closed_from),
    ]


def calibration_scenario(suite: Sequence[Scenario], scenario: Scenario) -> Scenario | None:
    """The calibration scenario of ``scenario`` in ``suite``: same family, plant and loop
    (``closed_loop_from``), or None when the suite has none (its calibrated row then fails, naming why)."""
    return next((s for s in suite if s.is_calibration and s.family == scenario.family
                 and s.plant_name == scenario.plant_name and s.closed_loop_from == scenario.closed_loop_from), None)


def default_suite(learned_model: str | None = None, families: Sequence[str] = DEFAULT_FAMILIES,
                  plants: Sequence[str] = ("car",)) -> list[Scenario]:
    """The scenarios of suite version ``SUITE_VERSION``: every plant of ``plants`` and family of ``families``
    in turn (each with its own calibration scenarios), plus a learned attack in the paper family on the car
    if a model path is given (seed 110).

    Parameters
    ----------
    learned_model : path of a trained attacker (``agents``), or None.
    families : the families to include, a non-empty sequence of distinct names from :data:`FAMILIES`.
    plants : the plants of the zoo to include, a non-empty sequence of distinct keys of
        :data:`delay_env.PLANTS` (default the car; the full board has them all).
    """
    for what, names, allowed in (("families", families, FAMILIES), ("plants", plants, tuple(PLANTS))):
        if isinstance(names, str) or not names:
            raise ValueError(f"{what} must be a non-empty sequence of names from {allowed}, got {names!r}")
        for name in names:
            if name not in allowed:
                raise ValueError(f"{what} must hold names from {allowed}, got {name!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"{what} must not repeat a name, got {names!r}")
    if learned_model is not None and ("paper" not in families or "car" not in plants):
        raise ValueError(f"a learned attacker runs in the paper family on the car only, got families={families!r}, "
                         f"plants={plants!r}")
    suite = [scenario for plant in plants for family in families for scenario in family_suite(family, plant)]
    if learned_model is not None:
        suite.append(Scenario("learned", f"attack of the trained model {learned_model}", None, HORIZON, 110,
                              learned_model=str(learned_model)))
    return suite
