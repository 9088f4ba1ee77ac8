"""Golden digests: a digest of the numbers of every built-in detector and of the physics core on fixed seeds,
recorded in ``tests/golden_digests.json`` with the declared versions they were computed under.

``tests/test_golden_digests.py`` recomputes them: a digest that changes while its versions stay the same
means numbers changed without a version bump (the failure names the version to bump); after a bump, record
the new digests with

    python -m tests.golden            # records new and re-versioned cases only
    python -m tests.golden --check    # prints what differs, writes nothing

A recorded case whose versions are unchanged is never overwritten: that is the check this file exists for.
Numbers enter the digest rounded to :data:`SIGNIFICANT` significant digits, so that a rounding-level change
(a reordered sum) is not a change of numbers; booleans and integers enter exactly.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

import delay_env  # noqa: F401  (registers the environments)
from delay_env import PLANTS, LinearPlant, StepDelay, cruise_control, simulate
from delay_env.core import PHYSICS_VERSION, physics_versions
from delay_env.plant import FAMILIES
from delay_env.versions import package_versions
from detectors.registry import BUILTIN, load_detector
from experiments.board.bound import BOUND_VERSION
from experiments.board.oracle import ORACLE_VERSION
from experiments.board.suite import FAMILIES as SUITE_FAMILIES
from experiments.board.suite import FAMILY_VERSIONS, SCENARIOS_VERSION, family_suite

GOLDEN_FILE = Path(__file__).with_name("golden_digests.json")
#: Significant digits of a float in a digest.
SIGNIFICANT = 9
#: Version of the cases themselves (their inputs and what they digest): bumping it re-records every case.
CASES_VERSION = 1


def digest(*arrays) -> str:
    """SHA-256 over arrays (floats rounded to :data:`SIGNIFICANT` digits) and plain values."""
    h = hashlib.sha256()
    for value in arrays:
        array = np.asarray(value)
        if array.dtype.kind == "f":
            text = " ".join(f"{v:.{SIGNIFICANT - 1}e}" for v in array.ravel())
        else:
            text = " ".join(str(v) for v in array.ravel().tolist())
        h.update(f"{array.shape}:{text};".encode())
    return h.hexdigest()


# -- inputs of the detector cases: hand-written loops, independent of delay_env's simulator -----------------

def car_runs(n_runs: int = 4, n_steps: int = 400, onset: int = 150) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u, y, x0)`` of the car ``x+ = 0.99 x + u + w`` (Q = 1, R = 0.01) around 60 km/h under a noisy
    proportional driver; run r's measurement is delayed by ``(0, 2, 6, 12)[r % 4]`` steps from ``onset``."""
    rng = np.random.default_rng(20261221)
    x = np.full(n_runs, 60.0)
    xs, u = np.zeros((n_runs, n_steps)), np.zeros((n_runs, n_steps))
    for t in range(n_steps):
        xs[:, t] = x
        perceived = x + rng.normal(0.0, 1.0, n_runs)
        u[:, t] = np.clip(0.6 + 0.15 * (60.0 - perceived), -5.0, 5.0)
        x = 0.99 * x + u[:, t] + rng.normal(0.0, 1.0, n_runs)
    delays = np.array([0, 2, 6, 12] * n_runs)[:n_runs]
    steps = np.arange(n_steps)
    source = np.where(steps[None, :] >= onset, steps[None, :] - delays[:, None], steps[None, :])
    y = np.take_along_axis(xs, source, axis=1) + rng.normal(0.0, 0.1, (n_runs, n_steps))
    return u, y, y[:, 0].copy()


#: A two-state plant (not of the zoo, so that a change there moves no detector's digest).
TWO_STATE = LinearPlant(A=[[0.9, 0.1], [0.0, 0.95]], B=[[0.0], [0.1]], C=np.eye(2), Q=0.01 * np.eye(2),
                        R=0.01 * np.eye(2), dt=0.1)


def two_state_runs(n_runs: int = 4, n_steps: int = 300, onset: int = 100):
    """``(u, y, x0)`` of :data:`TWO_STATE` under noisy feedback on the second state; delays as :func:`car_runs`."""
    rng = np.random.default_rng(7)
    p = TWO_STATE
    x = np.zeros((n_runs, 2))
    xs, u = np.zeros((n_runs, n_steps, 2)), np.zeros((n_runs, n_steps, 1))
    for t in range(n_steps):
        xs[:, t] = x
        u[:, t, 0] = 1.0 - 0.5 * (x[:, 1] + rng.normal(0.0, 0.1, n_runs))
        x = x @ p.A.T + u[:, t] @ p.B.T + rng.normal(0.0, 0.1, (n_runs, 2))
    delays = np.array([0, 2, 6, 12] * n_runs)[:n_runs]
    steps = np.arange(n_steps)
    source = np.where(steps[None, :] >= onset, steps[None, :] - delays[:, None], steps[None, :])
    y = np.take_along_axis(xs, source[..., None], axis=1) + rng.normal(0.0, 0.1, (n_runs, n_steps, 2))
    return u, y, y[:, 0].copy()


def detector_numbers(name: str, plant: LinearPlant, runs) -> list:
    """A built-in's numbers on ``runs``: batch ``run`` and streaming ``update`` (runs 1 and 3 restarted
    with ``reset_runs`` at the middle step), with its threshold and alarm side; ``["refused"]`` for a plant
    it does not take."""
    u, y, x0 = runs
    try:
        det = load_detector(name, plant=plant)
    except ValueError:
        return ["refused"]
    batch = det.run(u, y, x0=x0)
    det.reset(y.shape[0], x0)
    restart = y.shape[1] // 2
    streamed, alarms, restarted = [], [], True
    for t in range(y.shape[1]):
        if t == restart:
            try:
                det.reset_runs(np.array([1, 3]), x0=y[[1, 3], t])
            except NotImplementedError:
                restarted = False
        statistic, alarm = det.update(u[:, t - 1] if t else None, y[:, t])
        streamed.append(np.array(statistic, dtype=float))
        alarms.append(np.array(alarm, dtype=bool))
    return [batch.statistic, batch.alarm, np.array(streamed), np.array(alarms), restarted,
            float(det.threshold), bool(det.alarm_on_low)]


# -- the physics core: the simulator per plant and family, the environments, the scenario families ----------

def simulator_numbers(plant_name: str, family: str) -> list:
    """``simulate`` on a zoo plant's loop of ``family``: open loop with a 3-step delay, then closed loop."""
    model = PLANTS[plant_name]()
    out = []
    for closed in (None, 150):
        controller = model.controller(family, closed)
        traj = simulate(model.plant, controller, StepDelay(delay=3, start=(60, 120)), 3, 300, seed=11, x0=model.x0,
                        noise_after_channel=family == "realistic")
        out += [traj.x, traj.y_true, traj.y, traj.u, traj.delay, traj.onset]
    return out


def environment_numbers(family: str) -> list:
    """``DelayAttack-v0`` (bare) and ``DelayDetect-v0``, single and native vector envs, 250 seeded steps of
    actions drawn from a fixed generator."""
    from delay_env.envs import DelayAttackVectorEnv, DelayDetectVectorEnv

    out = []
    actions = np.random.default_rng(3)
    envs = [gym.make("DelayAttack-v0", detector=None, family=family, horizon=200),
            gym.make("DelayDetect-v0", family=family),
            DelayAttackVectorEnv(num_envs=3, detector=None, family=family, horizon=200),
            DelayDetectVectorEnv(num_envs=3, family=family)]
    for env in envs:
        obs, _ = env.reset(seed=5)
        out.append(obs)
        space = env.action_space
        for _ in range(250):
            action = actions.integers(0, space.nvec if hasattr(space, "nvec") else space.n)
            obs, reward, terminated, truncated, _ = env.step(action)
            out += [obs, reward, terminated, truncated]
        env.close()
    return out


def family_numbers(family: str) -> list:
    """The first two runs of every scenario of ``family`` on the car, as the board simulates them."""
    out = []
    for scenario in family_suite(family):
        out += [*scenario.simulate(0, 2), scenario.description]
    return out


def oracle_numbers() -> list:
    """The calibrated oracle's statistic on the first three runs of ``population/table1`` with their paths."""
    from delay_env import run_generators
    from experiments.board.oracle import _models, oracle_statistic, relative_paths

    scenario = next(s for s in family_suite("population") if s.name == "table1")
    u, y, onset, x0 = scenario.simulate(0, 3)
    process = scenario.schedule.process(run_generators(scenario.seed, 3, stream="attack"), scenario.n_steps)
    path = relative_paths(process.take(scenario.n_steps), np.asarray(onset), scenario.n_steps)
    return [oracle_statistic(_models(scenario, 0, 3), u, y, x0, path)]


def bound_numbers() -> list:
    """The asymptotic reference of ``population/ramp`` on 12 runs, each with its own loop."""
    from experiments.board.bound import BoundTask, run_bound

    scenario = next(s for s in family_suite("population") if s.name == "ramp")
    found = run_bound(BoundTask(scenario, 0.01, runs=12))
    return [found["add_s"], found["add_se_s"], found["log_gamma"], found["runs"]]


# -- the cases: name -> (versions it depends on, how to compute its numbers, which version to bump) ---------

class Case:
    def __init__(self, versions: Callable[[], dict], numbers: Callable[[], list], bump: str) -> None:
        self.versions, self.numbers, self.bump = versions, numbers, bump

    def record(self) -> dict:
        return {"versions": {**self.versions(), "cases": CASES_VERSION}, "digest": digest(*self.numbers())}


def _detector_case(name: str) -> Case:
    cls = BUILTIN[name]

    def numbers() -> list:
        return [*detector_numbers(name, cruise_control(), car_runs()),
                *detector_numbers(name, TWO_STATE, two_state_runs())]

    return Case(lambda: {"detector": cls.version}, numbers,
                f"{cls.__qualname__}.version in {cls.__module__.replace('.', '/')}.py")


def cases() -> dict[str, Case]:
    """Every golden case: one per built-in detector, per plant and family of the simulator, per family of the
    environments and per scenario family."""
    physics = "PHYSICS_VERSION in delay_env/core.py"
    found = {f"detector:{name}": _detector_case(name) for name in BUILTIN}
    for plant in PLANTS:
        for family in FAMILIES:
            versions = physics_versions(PLANTS[plant]().plant)
            found[f"simulator:{plant}:{family}"] = Case(
                lambda v=versions: v, lambda p=plant, f=family: simulator_numbers(p, f),
                "VECTOR_PHYSICS_VERSION in delay_env/core.py" if "vector_physics" in versions else physics)
    for family in FAMILIES:
        found[f"environments:{family}"] = Case(lambda: {"physics": PHYSICS_VERSION},
                                               lambda f=family: environment_numbers(f), physics)
    for family in SUITE_FAMILIES:
        found[f"family:{family}"] = Case(
            lambda f=family: {"physics": PHYSICS_VERSION, "suite": SCENARIOS_VERSION, "family": FAMILY_VERSIONS[f]},
            lambda f=family: family_numbers(f),
            f"FAMILY_VERSIONS[{family!r}] in experiments/board/suite.py (or PHYSICS_VERSION, if the simulator's "
            "cases fail too)")
    found["oracle"] = Case(lambda: {"oracle": ORACLE_VERSION, "physics": PHYSICS_VERSION,
                                    "family": FAMILY_VERSIONS["population"]}, oracle_numbers,
                           "ORACLE_VERSION in experiments/board/oracle.py")
    found["bound"] = Case(lambda: {"bound": BOUND_VERSION, "physics": PHYSICS_VERSION,
                                   "family": FAMILY_VERSIONS["population"]}, bound_numbers,
                          "BOUND_VERSION in experiments/board/bound.py")
    return found


def load() -> dict:
    return json.loads(GOLDEN_FILE.read_text()) if GOLDEN_FILE.is_file() else {"packages": {}, "cases": {}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], prog="python -m tests.golden")
    parser.add_argument("--check", action="store_true", help="print what differs, write nothing")
    parser.add_argument("names", nargs="*", help="cases (default: all)")
    args = parser.parse_args(argv)
    golden = load()
    every = cases()
    unknown = [n for n in args.names if n not in every]
    if unknown:
        parser.error(f"unknown cases {unknown}; known: {', '.join(every)}")
    refused = 0
    for name in args.names or every:
        now, before = every[name].record(), golden["cases"].get(name)
        if before == now:
            continue
        if before is not None and before["versions"] == now["versions"]:
            print(f"{name}: numbers changed without a version bump: bump {every[name].bump}; not recorded")
            refused += 1
            continue
        print(f"{name}: {'new' if before is None else 'versions ' + str(before['versions'])} -> {now['versions']}")
        if not args.check:
            golden["cases"][name] = now
    if not args.check:
        golden["packages"] = package_versions()
        golden["cases"] = dict(sorted(golden["cases"].items()))
        GOLDEN_FILE.write_text(json.dumps(golden, indent=1) + "\n")
    return 1 if refused else 0


if __name__ == "__main__":
    raise SystemExit(main())
