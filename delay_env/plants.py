"""The plant zoo: the paper's car and multi-state plants of the CPS-security literature, each with its
operating point, units, noise levels, controller and the source of its model.

``PLANTS`` maps names to factories; each factory returns a :class:`PlantModel`, whose ``plant`` is the
discrete :class:`~delay_env.plant.LinearPlant` (zero-order hold, :func:`discretize`) and whose
:meth:`PlantModel.controller` builds the loop of a scenario family:

- ``"paper"``: the controller acts on the undelayed measurement (a :class:`~delay_env.plant.ProportionalController`),
  as the paper's driver does; from ``closed_loop_from`` on it acts on the delivered (attackable) one;
- ``"realistic"``: an operator who never sees the attacked sensor drives first (a
  :class:`~delay_env.plant.HumanDriver`: a human with reaction lag and noisy perception for the two
  vehicles, the local controller on its own, independent sensor for the machines), then the controller on
  the delivered measurement.

All models are in deviation coordinates around their operating point except the car (absolute speed, as
in the paper). Noise levels that the sources do not give are stated as choices in each factory's docstring
and in ``docs/plants/``; they are set so that a delay is neither trivial nor hopeless to see: one step's
change of an output is of the order of its sensor noise.

    from delay_env.plants import PLANTS
    model = PLANTS["quadruple_tank"]()
    model.plant.A, model.dt, model.output_names
    gym.make("DelayAttack-v0", plant="quadruple_tank", family="realistic")
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.signal

from delay_env.plant import (
    DRIVER_BIAS_STD,
    DRIVER_BIAS_TIME,
    DRIVER_GAIN,
    DRIVER_LAG,
    DRIVER_PERCEPTION_STD,
    FAMILIES,
    PAPER_SPEED,
    PAPER_U_MAX,
    HumanDriver,
    LinearPlant,
    ProportionalController,
    cruise_control,
    family_loop,
)
from delay_env.population import POPULATIONS
from delay_env.validation import as_matrix, integer, positive_float


def discretize(A_c, B_c, Q_c, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``dx = (A_c x + B_c u) dt + dW``, ``E[dW dW^T] = Q_c dt``.

    Returns ``(A, B, Q)`` with ``A = exp(A_c dt)``, ``B = int_0^dt exp(A_c s) ds B_c`` (scipy's
    ``cont2discrete``) and ``Q = int_0^dt exp(A_c s) Q_c exp(A_c s)^T ds`` (Van Loan's method, 1978).
    """
    A_c = as_matrix("A_c", A_c)
    n = A_c.shape[0]
    if A_c.shape != (n, n):
        raise ValueError(f"A_c must be square, got shape {A_c.shape}")
    B_c = as_matrix("B_c", B_c, shape=(n, None))
    Q_c = as_matrix("Q_c", Q_c, shape=(n, n))
    dt = positive_float("dt", dt)
    A, B, *_ = scipy.signal.cont2discrete((A_c, B_c, np.eye(n), np.zeros((n, B_c.shape[1]))), dt, method="zoh")
    van_loan = np.zeros((2 * n, 2 * n))
    van_loan[:n, :n], van_loan[:n, n:], van_loan[n:, n:] = -A_c, Q_c, A_c.T
    F = scipy.linalg.expm(van_loan * dt)
    Q = F[n:, n:].T @ F[:n, n:]
    return A, B, (Q + Q.T) / 2


def lqr_gain(plant: LinearPlant, state_weight, input_weight) -> np.ndarray:
    """Discrete LQR state-feedback gain ``K`` (``u = -K x``) from scipy's discrete algebraic Riccati solver."""
    P = scipy.linalg.solve_discrete_are(plant.A, plant.B, state_weight, input_weight)
    return np.linalg.solve(input_weight + plant.B.T @ P @ plant.B, plant.B.T @ P @ plant.A)


@dataclass(frozen=True, eq=False)
class PlantModel:
    """A plant of the zoo with everything a scenario needs besides the attack.

    Parameters
    ----------
    name : key in :data:`PLANTS`.
    description : one line.
    source : where the model and its parameters come from.
    plant : the discrete model (``plant.dt`` its sampling time in seconds).
    state_names, output_names, input_names : one label with its unit per state, output and input.
    x0 : (n_x,) initial true state: the closed loop's equilibrium under the controller (the paper's 60 km/h
        for the car).
    ref : (n_y,) the controller's reference output.
    gain : (n_u, n_y) gain of the controller on the measurement, ``u = clip(gain (ref - y), -u_max, u_max)``.
    u_max : input saturation (in the input's units; one bound for all inputs).
    operator_gain : (n_u, n_y) gain of the realistic family's operator (who acts on his own perception).
    operator_lag : his reaction lag in steps.
    perception_std, perception_bias_std : (n_y,) his white perception noise and slow estimation error.
    perception_bias_time : persistence of that error in seconds (0: none).
    failure_bound : (n_y,) or None: ``|y_true - ref|`` beyond which the plant has failed (the pendulum fell);
        the environments end the episode there.
    """

    name: str
    description: str
    source: str
    plant: LinearPlant
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    input_names: tuple[str, ...]
    x0: np.ndarray
    ref: np.ndarray
    gain: np.ndarray
    u_max: float
    operator_gain: np.ndarray
    operator_lag: int
    perception_std: np.ndarray
    perception_bias_std: np.ndarray
    perception_bias_time: float = 0.0
    failure_bound: np.ndarray | None = None
    car: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        p = self.plant
        for names, size, what in ((self.state_names, p.n_x, "state_names"), (self.output_names, p.n_y, "output_names"),
                                  (self.input_names, p.n_u, "input_names")):
            if len(names) != size:
                raise ValueError(f"{what} must name {size} entries, got {names!r}")
        if self.failure_bound is not None:
            bound = np.asarray(self.failure_bound, dtype=float).reshape(-1)
            if bound.shape != (p.n_y,) or np.any(np.isnan(bound)) or np.any(bound <= 0):
                raise ValueError(f"failure_bound must be {p.n_y} numbers > 0 (inf: none), got {self.failure_bound!r}")
            bound.setflags(write=False)
            object.__setattr__(self, "failure_bound", bound)
        vectors = {"x0": p.n_x, "ref": p.n_y, "perception_std": p.n_y, "perception_bias_std": p.n_y}
        for key, size in vectors.items():
            value = np.asarray(getattr(self, key), dtype=float).reshape(-1)
            if value.shape != (size,) or not np.all(np.isfinite(value)):
                raise ValueError(f"{key} must be {size} finite numbers, got {getattr(self, key)!r}")
            value.setflags(write=False)
            object.__setattr__(self, key, value)
        for key in ("gain", "operator_gain"):
            object.__setattr__(self, key, as_matrix(key, getattr(self, key), shape=(p.n_u, p.n_y)))
        object.__setattr__(self, "u_max", positive_float("u_max", self.u_max))
        integer("operator_lag", self.operator_lag, minimum=0)

    @property
    def dt(self) -> float:
        return self.plant.dt

    def failed(self, x: np.ndarray) -> np.ndarray:
        """Per run of the states ``x`` (n_runs, n_x): whether the plant has failed, ``|C x - ref| >
        failure_bound`` in some output (never without a bound)."""
        if self.failure_bound is None:
            return np.zeros(x.shape[0], dtype=bool)
        return (np.abs(x @ self.plant.C.T - self.ref) > self.failure_bound).any(axis=1)

    def controller(self, family: str = "paper", closed_loop_from: int | None = None) -> ProportionalController:
        """The loop of ``family`` (see the module docstring); the car's are the paper's and the realistic
        family's defaults, bit for bit."""
        if family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
        if self.car:
            return (HumanDriver if family == "realistic" else ProportionalController)(closed_loop_from=closed_loop_from)
        if family == "paper":
            return ProportionalController(ref=self.ref, gain=self.gain, u_max=self.u_max,
                                          closed_loop_from=closed_loop_from)
        corr = float(np.exp(-self.dt / self.perception_bias_time)) if self.perception_bias_time > 0 else 0.0
        return HumanDriver(ref=self.ref, gain=self.operator_gain, u_max=self.u_max, closed_loop_from=closed_loop_from,
                           lag=self.operator_lag, perception_std=self.perception_std,
                           perception_bias_std=self.perception_bias_std, perception_bias_corr=corr,
                           cruise_gain=self.gain)


def _equilibrium(plant: LinearPlant, gain: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Fixed point of ``x = A x + B gain (ref - C x)`` (the noise-free, unsaturated closed loop)."""
    closed = np.eye(plant.n_x) - plant.A + plant.B @ gain @ plant.C
    return np.linalg.solve(closed, plant.B @ gain @ ref)


def car() -> PlantModel:
    """The paper's car (Sec. VI-A): speed in km/h, ``x+ = 0.99 x + u + w``, dt = 0.1 s, Q = 1, R = 0.01,
    controller gain 1 with |u| <= 5 around 60 km/h; realistic operator: the human driver of
    ``docs/driver_model.md``."""
    return PlantModel(
        name="car", description="the paper's cruise-control car (one state, speed measured)",
        source="Eriksson et al., Sec. VI-A (the paper this project implements)", plant=cruise_control(),
        state_names=("speed [km/h]",), output_names=("speed [km/h]",), input_names=("speed change [km/h per step]",),
        x0=[PAPER_SPEED], ref=[PAPER_SPEED], gain=[[1.0]], u_max=PAPER_U_MAX, operator_gain=[[DRIVER_GAIN]],
        operator_lag=DRIVER_LAG, perception_std=[DRIVER_PERCEPTION_STD], perception_bias_std=[DRIVER_BIAS_STD],
        perception_bias_time=DRIVER_BIAS_TIME, car=True)


#: Longitudinal vehicle: speed 20 m/s (72 km/h), drag time constant of a 1500 kg car with c_d A = 0.66 m^2
#: at that speed (rho c_d A v / m = 1 / 95 s), sampling 0.1 s.
VEHICLE_DRAG_TIME = 95.0


def longitudinal_vehicle() -> PlantModel:
    """A car following a leader at constant speed (adaptive cruise control, platooning): gap and speed.

    States and outputs (both measured: radar gap and wheel speed): ``x = (gap - desired gap [m], speed -
    leader speed [m/s])``; ``d gap / dt = -(v - v_leader)``, ``d v / dt = -(v - v_leader) / tau + u + w``
    with ``u`` the commanded acceleration deviation [m/s^2], ``tau`` = :data:`VEHICLE_DRAG_TIME` (linearised
    aerodynamic drag at 20 m/s). Controller: the constant-spacing PD law ``u = 0.2 gap_error - 0.7
    speed_error`` (``gain = [[-0.2, 0.7]]``, damping ~0.8 at 0.45 rad/s), ``|u| <= 2 m/s^2`` (ISO 15622's
    comfort range). Noise (choices): acceleration disturbance of intensity 0.1 m^2/s^3 (road, wind), radar
    gap std 0.1 m, speed std 0.05 m/s. Realistic operator: a human driver with the car's 0.4 s lag and gains
    [[-0.1, 0.4]], perception noise (1.0 m, 0.3 m/s) and a slow estimation error (2.0 m, 0.5 m/s, 20 s).
    Sources: Rajamani, *Vehicle Dynamics and Control*, 2nd ed., Springer 2012, Ch. 5-7 (longitudinal
    dynamics, ACC); Ploeg et al., IEEE TITS 15(2), 2014 (the platooning model).
    """
    dt = 0.1
    A, B, Q = discretize([[0.0, -1.0], [0.0, -1.0 / VEHICLE_DRAG_TIME]], [[0.0], [1.0]], np.diag([0.0, 0.1]), dt)
    plant = LinearPlant(A=A, B=B, C=np.eye(2), Q=Q, R=np.diag([0.1**2, 0.05**2]), dt=dt)
    gain, ref = np.array([[-0.2, 0.7]]), np.zeros(2)
    return PlantModel(
        name="longitudinal_vehicle", description="car following a leader: gap and speed, both measured",
        source="Rajamani 2012 (Ch. 5-7); Ploeg et al. 2014", plant=plant,
        state_names=("gap error [m]", "speed error [m/s]"), output_names=("gap error [m]", "speed error [m/s]"),
        input_names=("acceleration [m/s^2]",), x0=_equilibrium(plant, gain, ref), ref=ref, gain=gain, u_max=2.0,
        operator_gain=[[-0.1, 0.4]], operator_lag=DRIVER_LAG, perception_std=[1.0, 0.3],
        perception_bias_std=[2.0, 0.5], perception_bias_time=DRIVER_BIAS_TIME)


def dc_motor() -> PlantModel:
    """Armature-controlled DC motor: speed and current, speed measured.

    ``J dw/dt = -b w + K i``, ``L di/dt = -K w - R i + V`` with the textbook's J = 0.01 kg m^2, b = 0.1 N m s,
    K = 0.01 N m/A, R = 1 ohm, L = 0.5 H; sampling 0.01 s. Controller: proportional speed control with the
    textbook's Kp = 100 V/(rad/s) around the reference 1 rad/s, ``|V| <= 24 V`` (supply). Noise (choices):
    load-torque and voltage disturbances of intensities 0.01 (rad/s)^2/s and 0.001 A^2/s, tachometer std
    0.01 rad/s. Realistic operator: the drive's own controller on its own encoder (same gain, independent
    noise of the same std, no lag); the attacked sensor is the networked one.
    Source: Messner & Tilbury, *Control Tutorials for MATLAB and Simulink* (University of Michigan), "DC
    Motor Speed: System Modeling".
    """
    J, b, K, R, L, dt = 0.01, 0.1, 0.01, 1.0, 0.5, 0.01
    A, B, Q = discretize([[-b / J, K / J], [-K / L, -R / L]], [[0.0], [1.0 / L]], np.diag([0.01, 0.001]), dt)
    plant = LinearPlant(A=A, B=B, C=[[1.0, 0.0]], Q=Q, R=[[0.01**2]], dt=dt)
    gain, ref = np.array([[100.0]]), np.array([1.0])
    return PlantModel(
        name="dc_motor", description="DC motor: speed and current, speed measured",
        source="Control Tutorials for MATLAB and Simulink (Messner & Tilbury), DC Motor Speed", plant=plant,
        state_names=("speed [rad/s]", "current [A]"), output_names=("speed [rad/s]",), input_names=("voltage [V]",),
        x0=_equilibrium(plant, gain, ref), ref=ref, gain=gain, u_max=24.0, operator_gain=gain, operator_lag=0,
        perception_std=[0.01], perception_bias_std=[0.0])


#: Johansson's quadruple-tank process at its minimum-phase operating point P-: tank areas [cm^2], outlet
#: areas [cm^2], levels [cm], pump gains [cm^3/(V s)], valve splits, level-sensor gain [V/cm], g [cm/s^2].
QUADRUPLE_TANK = {"areas": (28.0, 32.0, 28.0, 32.0), "outlets": (0.071, 0.057, 0.071, 0.057),
                  "levels": (12.4, 12.7, 1.8, 1.4), "pump_gains": (3.33, 3.35), "valves": (0.70, 0.60),
                  "sensor_gain": 0.50, "g": 981.0}


def quadruple_tank() -> PlantModel:
    """Johansson's quadruple-tank process linearised at its minimum-phase operating point P-.

    Four level deviations [cm] (tanks 1, 2 below tanks 3, 4), two pump voltage deviations [V], two level
    sensors [V] on the lower tanks (0.5 V/cm); the linearisation of Johansson's eq. (2) with time constants
    ``T_i = A_i / a_i sqrt(2 h_i / g)`` = 63, 90, 24, 30 s; sampling 1 s. Controller: decentralised
    proportional control with Johansson's gains K1 = 3.0, K2 = 2.7 (his PI controller without the
    integrator), ``|u| <= 3 V`` (pumps at 3 V of 0 ... 10 V). Noise (choices): inflow disturbances of
    intensity 0.01 cm^2/s per tank, sensor std 0.05 V. Realistic operator: the local controllers on their
    own level sensors (independent noise of the same std, no lag).
    Sources: K. H. Johansson, "The quadruple-tank process", IEEE TCST 8(3): 456-465, 2000 (model, P-, the
    controller); a standard testbed of attack detection, e.g. Teixeira et al., Automatica 51: 135-148, 2015.
    """
    c = QUADRUPLE_TANK
    area, outlet, level = (np.array(c[k]) for k in ("areas", "outlets", "levels"))
    (k1, k2), (g1, g2) = c["pump_gains"], c["valves"]
    T = area / outlet * np.sqrt(2 * level / c["g"])
    A_c = np.diag(-1 / T)
    A_c[0, 2], A_c[1, 3] = area[2] / (area[0] * T[2]), area[3] / (area[1] * T[3])
    B_c = np.array([[g1 * k1 / area[0], 0], [0, g2 * k2 / area[1]], [0, (1 - g2) * k2 / area[2]],
                    [(1 - g1) * k1 / area[3], 0]])
    dt = 1.0
    A, B, Q = discretize(A_c, B_c, 0.01 * np.eye(4), dt)
    C = np.zeros((2, 4))
    C[0, 0] = C[1, 1] = c["sensor_gain"]
    plant = LinearPlant(A=A, B=B, C=C, Q=Q, R=0.05**2 * np.eye(2), dt=dt)
    gain, ref = np.diag([3.0, 2.7]), np.zeros(2)
    return PlantModel(
        name="quadruple_tank", description="quadruple-tank process (four levels, two pumps, two level sensors)",
        source="Johansson 2000 (IEEE TCST 8(3)); Teixeira et al. 2015 (Automatica 51)", plant=plant,
        state_names=tuple(f"level {i} [cm]" for i in range(1, 5)),
        output_names=("level sensor 1 [V]", "level sensor 2 [V]"), input_names=("pump 1 [V]", "pump 2 [V]"),
        x0=_equilibrium(plant, gain, ref), ref=ref, gain=gain, u_max=3.0, operator_gain=gain, operator_lag=0,
        perception_std=[0.05, 0.05], perception_bias_std=[0.0, 0.0])


#: Inverted pendulum on a cart: cart mass [kg], pendulum mass [kg], cart friction [N s/m], pendulum
#: inertia [kg m^2], g [m/s^2], distance to the pendulum's centre of mass [m].
PENDULUM = {"cart_mass": 0.5, "mass": 0.2, "friction": 0.1, "inertia": 0.006, "g": 9.8, "length": 0.3}


def inverted_pendulum() -> PlantModel:
    """Inverted pendulum on a cart, linearised upright: open-loop unstable (pole at +5.6 rad/s), stabilised
    by LQR state feedback on all four measured states.

    States and outputs: cart position [m], cart speed [m/s], pendulum angle from upright [rad], angular
    rate [rad/s]; input: force on the cart [N], ``|F| <= 20 N``; sampling 0.01 s. Controller: discrete LQR
    with the textbook's weights Q = diag(5000, 0, 100, 0), R = 1 (scipy's DARE), ``gain = K`` with ``u =
    K (0 - y)``. A delay of 0.04 s in the loop already destabilises it. Noise (choices): force disturbance
    of intensity 0.01 N^2 s through the input channel plus 1e-6 per state, sensor std 0.01 m, 0.03 m/s,
    0.01 rad, 0.03 rad/s. The plant fails (the episode ends) when the angle leaves +-0.5 rad or the cart
    +-2 m. Realistic operator: the same controller on its own sensors (independent noise, no lag).
    Source: Messner & Tilbury, *Control Tutorials for MATLAB and Simulink*, "Inverted Pendulum: System
    Modeling" and "State-Space Methods for Controller Design".
    """
    c = PENDULUM
    M, m, b, inertia, g, length = (c[k] for k in ("cart_mass", "mass", "friction", "inertia", "g", "length"))
    p = inertia * (M + m) + M * m * length**2
    A_c = np.array([[0, 1, 0, 0], [0, -(inertia + m * length**2) * b / p, m**2 * g * length**2 / p, 0],
                    [0, 0, 0, 1], [0, -m * length * b / p, m * g * length * (M + m) / p, 0]])
    B_c = np.array([[0.0], [(inertia + m * length**2) / p], [0.0], [m * length / p]])
    dt = 0.01
    A, B, Q = discretize(A_c, B_c, 0.01 * B_c @ B_c.T + 1e-6 * np.eye(4), dt)
    plant = LinearPlant(A=A, B=B, C=np.eye(4), Q=Q, R=np.diag([0.01**2, 0.03**2, 0.01**2, 0.03**2]), dt=dt)
    gain = lqr_gain(plant, np.diag([5000.0, 0.0, 100.0, 0.0]), np.array([[1.0]]))
    std = np.sqrt(np.diag(plant.R))
    return PlantModel(
        name="inverted_pendulum", description="inverted pendulum on a cart (unstable, LQR-stabilised)",
        source="Control Tutorials for MATLAB and Simulink (Messner & Tilbury), Inverted Pendulum", plant=plant,
        state_names=("cart position [m]", "cart speed [m/s]", "angle [rad]", "angular rate [rad/s]"),
        output_names=("cart position [m]", "cart speed [m/s]", "angle [rad]", "angular rate [rad/s]"),
        input_names=("force [N]",), x0=np.zeros(4), ref=np.zeros(4), gain=gain, u_max=20.0, operator_gain=gain,
        operator_lag=0, perception_std=std, perception_bias_std=np.zeros(4),
        failure_bound=[2.0, np.inf, 0.5, np.inf])


#: The zoo: name -> factory of a :class:`PlantModel`.
PLANTS: dict[str, Callable[[], PlantModel]] = {
    "car": car,
    "longitudinal_vehicle": longitudinal_vehicle,
    "dc_motor": dc_motor,
    "quadruple_tank": quadruple_tank,
    "inverted_pendulum": inverted_pendulum,
}


def plant_model(name: str) -> PlantModel:
    """The zoo's plant ``name`` (a key of :data:`PLANTS`)."""
    if not isinstance(name, str) or name not in PLANTS:
        raise ValueError(f"plant must be one of {', '.join(PLANTS)} (delay_env.PLANTS), got {name!r}")
    return PLANTS[name]()




Loop = tuple[LinearPlant, ProportionalController, bool, "PlantModel | None"]


#: The environments' families: the two loop families and the populations of :mod:`delay_env.population`,
#: whose episodes each draw their own driver and plant around the realistic loop.
ENV_FAMILIES = (*FAMILIES, *POPULATIONS)


def episode_loops(family: str, plant: LinearPlant, operator, runs, rngs, values: dict | None, n_runs: int
                  ) -> tuple[list | None, dict | None]:
    """The true loops of ``runs`` (indices) for this episode, from their generators ``rngs`` (which the draw
    advances): for a population family ``(plant, operator)`` pairs drawn around ``plant`` and ``operator``
    (:meth:`delay_env.population.LoopPopulation.draw_loops`), for the others None. Also returns every run's
    drawn values, ``values`` ((n_runs,) arrays by name, created at the first draw) with ``runs`` updated: what
    evaluators read as ground truth (None outside a population)."""
    if family not in POPULATIONS:
        return None, values
    loops, drawn = POPULATIONS[family].draw_loops(plant, operator, rngs)
    if values is None:
        values = {name: np.zeros(n_runs, dtype=value.dtype) for name, value in drawn.items()}
    for name, value in drawn.items():
        values[name][runs] = value
    return loops, values


def loop_info(values: dict | None) -> dict:
    """A single env's reset info about its episode's drawn loop: ``{"loop": {name: value}}`` for a population
    family (the factors of :data:`delay_env.population.PARAMETERS` and ``lag_steps``), ``{}`` otherwise."""
    return {} if values is None else {"loop": {k: v[0].item() for k, v in values.items()}}


def env_loop(plant, family: str, controller: ProportionalController | None = None,
             closed_loop_from: int | None = None) -> Loop:
    """``(plant, controller, noise_after_channel, model)`` of an environment.

    ``plant``: None (the paper's car), a zoo name or :class:`PlantModel` (its controller for ``family``), or a
    :class:`~delay_env.plant.LinearPlant` (a custom plant with the family's car controllers; give
    ``controller`` for other shapes). ``model`` is the zoo entry (None for a custom plant). A population family
    (``"population"``, ``"shifted"``) gives the realistic loop, the nominal one around which
    :func:`episode_loops` draws each episode's.
    """
    if family in POPULATIONS:
        family = "realistic"
    elif family not in FAMILIES:
        raise ValueError(f"family must be one of {ENV_FAMILIES}, got {family!r}")
    model = plant_model(plant) if isinstance(plant, str) else plant if isinstance(plant, PlantModel) else None
    if model is None:
        if plant is not None and not isinstance(plant, LinearPlant):
            raise ValueError(f"plant must be a name of delay_env.PLANTS ({', '.join(PLANTS)}), a PlantModel or a "
                             f"LinearPlant, got {plant!r}")
        controller, noise_after_channel = family_loop(family, controller, closed_loop_from)
        return cruise_control() if plant is None else plant, controller, noise_after_channel, None
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if controller is None:
        controller = model.controller(family, closed_loop_from)
    elif closed_loop_from is not None:
        raise ValueError("give closed_loop_from either directly or inside controller, not both")
    return model.plant, controller, family == "realistic", model


__all__ = ["ENV_FAMILIES", "PLANTS", "PlantModel", "car", "dc_motor", "discretize", "env_loop", "episode_loops",
           "inverted_pendulum", "longitudinal_vehicle", "loop_info", "lqr_gain", "plant_model", "quadruple_tank"]
