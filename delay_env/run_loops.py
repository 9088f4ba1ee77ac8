"""Per-run loop parameters of :class:`delay_env.core.LoopCore`: every run can have its own true plant and
operator (a population of loops, :mod:`delay_env.population`) around the core's nominal ones.

A run's loop is a ``(plant, controller)`` pair with the core's structure: the same dimensions, sampling
time and output matrix ``C`` (the sensor), and a controller of the core's exact type
(:class:`~delay_env.plant.ProportionalController` or :class:`~delay_env.plant.HumanDriver`) with the same
``closed_loop_from``. What may differ: ``A``, ``B``, ``Q``, ``R``, the gains, reference, saturation and, for
a human driver, the reaction lag and the perception noise.
"""

from __future__ import annotations

import numpy as np

from delay_env.plant import HumanDriver, LinearPlant, ProportionalController

#: The per-run fields, each stored as an (n_runs, ...) array.
FIELDS = ("A", "B", "Q_sqrt", "R_sqrt", "gain", "cruise_gain", "ref", "u_max", "lag", "rho", "bias_std",
          "innovation_std", "perception_std")


def loop_row(plant: LinearPlant, controller: ProportionalController) -> dict[str, np.ndarray]:
    """One run's loop as arrays: plant matrices, gains as (n_u, n_y) matrices, per-output stds (zero lag and
    noise for the paper's controller, whose cruise gain is its gain)."""
    n_u, n_y = plant.n_u, plant.n_y

    def matrix(gain) -> np.ndarray:
        gain = np.asarray(gain, dtype=float)
        return gain if gain.ndim == 2 else gain * np.eye(n_u, n_y)

    def per_output(value) -> np.ndarray:
        return np.broadcast_to(np.asarray(value, dtype=float), (n_y,))

    human = isinstance(controller, HumanDriver)
    if human:
        assert isinstance(controller, HumanDriver)
        lag, rho = controller.lag, controller.perception_bias_corr
        bias, innovation = controller.perception_bias_std, controller.perception_bias_innovation_std
        perception, cruise = controller.perception_std, controller.cruise_gain
    else:
        lag, rho, bias, innovation, perception, cruise = 0, 0.0, 0.0, 0.0, 0.0, controller.gain
    return {"A": plant.A, "B": plant.B, "Q_sqrt": plant.Q_sqrt, "R_sqrt": plant.R_sqrt, "gain": matrix(controller.gain),
            "cruise_gain": matrix(cruise), "ref": per_output(controller.ref), "u_max": np.asarray(controller.u_max),
            "lag": np.asarray(lag), "rho": np.asarray(rho), "bias_std": per_output(bias),
            "innovation_std": per_output(innovation), "perception_std": per_output(perception)}


class RunLoops:
    """The loop parameters of ``n_runs`` runs ((n_runs, ...) arrays named as :data:`FIELDS`); every row is the
    nominal loop until :meth:`set` gives a run its own, and :meth:`reset` takes it back.

    ``lag`` is int64; the others float. ``own`` (n_runs,) marks the runs that have their own loop.
    """

    def __init__(self, n_runs: int, plant: LinearPlant, controller: ProportionalController) -> None:
        self.plant, self.controller = plant, controller
        self.nominal = loop_row(plant, controller)
        for name, value in self.nominal.items():
            dtype = np.int64 if name == "lag" else float
            setattr(self, name, np.array(np.broadcast_to(value, (n_runs, *np.shape(value))), dtype=dtype))  # a copy
        self.own = np.zeros(n_runs, dtype=bool)

    @property
    def largest_lag(self) -> int:
        return int(self.lag.max(initial=0))

    def set(self, r: int, plant: LinearPlant, controller: ProportionalController, *, what: str) -> None:
        """Give run ``r`` the loop ``(plant, controller)``; ``what`` names it in errors."""
        self.check(plant, controller, what=what)
        for name, value in loop_row(plant, controller).items():
            getattr(self, name)[r] = value
        self.own[r] = True

    def reset(self, r: int) -> None:
        """Give run ``r`` the nominal loop back."""
        if self.own[r]:
            for name, value in self.nominal.items():
                getattr(self, name)[r] = value
            self.own[r] = False

    def check(self, plant, controller, *, what: str) -> None:
        """Raise ValueError, naming ``what``, unless ``(plant, controller)`` has the nominal loop's structure."""
        nominal_plant, nominal_controller = self.plant, self.controller
        if not isinstance(plant, LinearPlant):
            raise ValueError(f"{what}: the plant must be a LinearPlant, got {plant!r}")
        dims = (plant.n_x, plant.n_y, plant.n_u)
        nominal_dims = (nominal_plant.n_x, nominal_plant.n_y, nominal_plant.n_u)
        if dims != nominal_dims:
            raise ValueError(f"{what}: the plant has (n_x, n_y, n_u) = {dims}, the core's {nominal_dims}")
        if plant.dt != nominal_plant.dt:
            raise ValueError(f"{what}: the plant's dt is {plant.dt}, the core's {nominal_plant.dt}")
        if not np.array_equal(plant.C, nominal_plant.C):
            raise ValueError(f"{what}: the plant's C is {plant.C.tolist()}, the core's {nominal_plant.C.tolist()} "
                             "(runs share the sensor)")
        if type(controller) is not type(nominal_controller) or type(controller) not in (ProportionalController,
                                                                                     HumanDriver):
            raise ValueError(f"{what}: the controller must be a {type(nominal_controller).__name__} like the core's "
                             f"(ProportionalController or HumanDriver, not a subclass), got {controller!r}")
        if controller.closed_loop_from != nominal_controller.closed_loop_from:
            raise ValueError(f"{what}: the controller's closed_loop_from is {controller.closed_loop_from}, the "
                             f"core's {nominal_controller.closed_loop_from} (per-run closing steps: closes_at)")
        controller.check_plant(plant)
