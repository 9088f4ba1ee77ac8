"""Populations of loops: each run draws its own operator and true plant around a plant's nominal loop.

A :class:`LoopPopulation` holds one range per parameter, each a factor on the nominal value (the operator
of :meth:`delay_env.plants.PlantModel.controller` in the realistic family, and the plant of the zoo), so
every plant has its own ranges around its own operator. Run ``r`` of seed ``s`` draws its factors
independently and uniformly, in the order of :data:`PARAMETERS`, from its own ``"population"`` stream
(:func:`delay_env.random.run_generators`): the same loop whatever the batch or chunk size. The detectors
are given the nominal plant, so the plant factors are a model mismatch.

The ranges and their sources are in ``docs/driver_model.md`` (section "Populations"). On the car
(nominal; ``population``; ``shifted``):

- reaction lag: 0.4 s; 0.3 ... 0.6 s; 0.7 ... 1.0 s
- driver gain: 0.15 per step; 0.10 ... 0.20; 0.075 ... 0.10
- perception noise and slow estimation error (each): 1.5 km/h; 1.0 ... 2.0 km/h; 2.25 ... 3.75 km/h
- sensor noise std: 0.1 km/h; 0.07 ... 0.14 km/h; 0.15 ... 0.2 km/h
- drag rate ``1 - a``: 0.01 per step; 0.008 ... 0.012; 0.012 ... 0.014
- input gain ``b``: 1; 0.95 ... 1.05; 1.05 ... 1.1
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from delay_env.plant import HumanDriver, LinearPlant

#: The drawn factors, in the order each run draws them.
PARAMETERS = ("lag", "gain", "perception", "bias", "sensor", "drift", "input")


@dataclass(frozen=True)
class LoopPopulation:
    """Ranges ``(low, high)`` of the factors a run draws, each on its nominal value.

    Parameters
    ----------
    lag : the operator's reaction lag (rounded to whole steps, >= 0).
    gain : the operator's proportional gain.
    perception : the std of his white observation noise.
    bias : the stationary std of his slow estimation error (its persistence time is kept).
    sensor : the std of the sensor noise (``R`` scales by its square).
    drift : ``A - I``, the plant's own dynamics per step (the car's drag).
    input : ``B``, the plant's input gain.
    """

    lag: tuple[float, float] = (0.75, 1.5)
    gain: tuple[float, float] = (2 / 3, 4 / 3)
    perception: tuple[float, float] = (2 / 3, 4 / 3)
    bias: tuple[float, float] = (2 / 3, 4 / 3)
    sensor: tuple[float, float] = (0.7, 1.4)
    drift: tuple[float, float] = (0.8, 1.2)
    input: tuple[float, float] = (0.95, 1.05)

    def __post_init__(self) -> None:
        for item in fields(self):
            raw = getattr(self, item.name)
            low, high = _range(item.name, raw)
            object.__setattr__(self, item.name, (low, high))

    def corners(self) -> list[dict[str, float]]:
        """Every combination of the ranges' ends (the extreme loops of the population)."""
        grid = np.array(np.meshgrid(*[getattr(self, name) for name in PARAMETERS], indexing="ij"))
        return [dict(zip(PARAMETERS, map(float, point), strict=True)) for point in grid.reshape(len(PARAMETERS), -1).T]

    def draw(self, rng: np.random.Generator) -> dict[str, float]:
        """One run's factors, drawn from ``rng`` in the order of :data:`PARAMETERS`."""
        return {name: float(rng.uniform(*getattr(self, name))) for name in PARAMETERS}

    def draw_loops(self, plant: LinearPlant, operator: HumanDriver, rngs: Sequence[np.random.Generator]
                   ) -> tuple[list[tuple[LinearPlant, HumanDriver]], dict[str, np.ndarray]]:
        """Each run's ``(plant, operator)`` from its generator, and the drawn values ((n_runs,) arrays: every
        factor of :data:`PARAMETERS` as drawn, and ``lag_steps``, the operator's lag in steps)."""
        draws = [self.draw(rng) for rng in rngs]
        loops = [loop(plant, operator, factors) for factors in draws]
        values = {name: np.array([d[name] for d in draws]) for name in PARAMETERS}
        values["lag_steps"] = np.array([op.lag for _, op in loops], dtype=np.int64)
        return loops, values

    def ranges(self) -> dict[str, tuple[float, float]]:
        """Every parameter's range, in the order of :data:`PARAMETERS`."""
        return {name: getattr(self, name) for name in PARAMETERS}


def _range(name: str, raw) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in raw)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a range (low, high) of factors, got {raw!r}") from None
    if not (np.isfinite(low) and np.isfinite(high) and 0.0 <= low <= high):
        raise ValueError(f"{name} must be a range 0 <= low <= high of finite factors, got {raw!r}")
    return low, high


def loop(plant: LinearPlant, operator: HumanDriver, factors: dict[str, float]) -> tuple[LinearPlant, HumanDriver]:
    """The loop ``(plant, operator)`` with ``factors`` (keys :data:`PARAMETERS`) applied to the nominal one."""
    if type(operator) is not HumanDriver:
        raise ValueError(f"a population varies a HumanDriver (the realistic family's operator), got {operator!r}")
    eye = np.eye(plant.n_x)
    sensor = factors["sensor"] ** 2
    true_plant = LinearPlant(A=eye + factors["drift"] * (plant.A - eye), B=factors["input"] * plant.B, C=plant.C,
                             Q=plant.Q, R=sensor * plant.R, dt=plant.dt)
    true_operator = HumanDriver(
        ref=operator.ref, gain=factors["gain"] * np.asarray(operator.gain), u_max=operator.u_max,
        closed_loop_from=operator.closed_loop_from, lag=int(np.rint(factors["lag"] * operator.lag)),
        perception_std=factors["perception"] * np.asarray(operator.perception_std),
        perception_bias_std=factors["bias"] * np.asarray(operator.perception_bias_std),
        perception_bias_corr=operator.perception_bias_corr, cruise_gain=operator.cruise_gain)
    return true_plant, true_operator


def operator_loop_radius(plant: LinearPlant, operator: HumanDriver) -> float:
    """Spectral radius of the linear loop the operator closes (no saturation, no noise): ``x_{t+1} = A x_t +
    B k (ref - C x_{t - lag})``; below 1 when the loop is stable."""
    n_x, lag = plant.n_x, operator.lag
    gain = np.asarray(operator.gain, dtype=float)
    gain = gain if gain.ndim == 2 else gain * np.eye(plant.n_u, plant.n_y)
    size = n_x * (lag + 1)  # state (x_t, x_{t-1}, ..., x_{t-lag})
    big = np.zeros((size, size))
    big[:n_x, :n_x] = plant.A
    big[:n_x, lag * n_x:] -= plant.B @ gain @ plant.C
    big[n_x:, :-n_x] += np.eye(size - n_x)
    return float(np.abs(np.linalg.eigvals(big)).max())


#: Seeds of the ``train`` population (:data:`POPULATIONS` ``["population"]``'s ranges): for fitting learned
#: detectors and any tuning, never ranked (:func:`experiments.seeds.check_disjoint`).
TRAIN_SEEDS = range(200_000_000, 210_000_000)


def train_seeds(seed: int, groups: int) -> list[int]:
    """The data seeds of training seed ``seed`` on the ``train`` population: one per simulation group, from
    :data:`TRAIN_SEEDS` (1000 groups per training seed)."""
    if not 0 <= seed < len(TRAIN_SEEDS) // 1000:
        raise ValueError(f"seed must be in [0, {len(TRAIN_SEEDS) // 1000}) with a population, got {seed}")
    if not 0 < groups <= 1000:
        raise ValueError(f"groups must be in [1, 1000], got {groups}")
    return [TRAIN_SEEDS.start + 1000 * seed + group for group in range(groups)]
#: The ranges of benchmark v4: ``population`` (its ``train`` and ``test`` seeds draw from it) and ``shifted``
#: (beyond every range of ``population``: longer lags, lower gains, more noise, more drag, more input gain).
POPULATIONS = {
    "population": LoopPopulation(),
    "shifted": LoopPopulation(lag=(1.75, 2.5), gain=(0.5, 2 / 3), perception=(1.5, 2.5), bias=(1.5, 2.5),
                              sensor=(1.5, 2.0), drift=(1.2, 1.4), input=(1.05, 1.1)),
}
