"""Linear Gaussian plant, the paper's cruise-control car, its proportional "human driver" and the
realistic family's :class:`HumanDriver` (``docs/driver_model.md``).

Time convention (see ``docs/design.md``): ``x_{t+1} = A x_t + B u_t + w_t``, ``y_t = C x_t + v_t``,
``w_t ~ N(0, Q)``, ``v_t ~ N(0, R)``; ``u_t`` is applied after ``y_t`` was measured.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from delay_env.validation import as_matrix, finite_float, integer, numeric_array, positive_float

#: Time increment of the paper's car model, seconds (Sec. VI-A).
CAR_DT = 0.1
#: Initial and reference speed of the paper's simulations, km/h (Sec. VI-A).
PAPER_SPEED = 60.0
#: Saturation of the paper's proportional controller, |u| <= 5 (Sec. VI-A).
PAPER_U_MAX = 5.0

# The realistic family's driver (docs/driver_model.md has the derivations and the sources).
#: Reaction lag of :class:`HumanDriver`, steps of 0.1 s (0.4 s: crossover-model effective delay, McRuer & Jex 1967).
DRIVER_LAG = 4
#: Proportional gain of :class:`HumanDriver` per step (crossover frequency 1.5 rad/s, phase margin ~43 deg).
DRIVER_GAIN = 0.15
#: Std of the driver's white observation noise, km/h (optimal-control model, Kleinman, Baron & Levison 1970).
DRIVER_PERCEPTION_STD = 1.5
#: Stationary std of the driver's slowly varying speed-estimation error, km/h.
DRIVER_BIAS_STD = 1.5
#: Persistence time of that error, s (the estimation errors of Treiber, Kesting & Helbing 2006).
DRIVER_BIAS_TIME = 20.0


@dataclass(frozen=True, eq=False)
class LinearPlant:
    """Discrete-time linear plant ``x+ = A x + B u + w``, ``y = C x + v``.

    Scalars are accepted and become 1x1 matrices. All matrices are stored as read-only float arrays.

    Parameters
    ----------
    A : (n_x, n_x) state transition matrix.
    B : (n_x, n_u) input matrix.
    C : (n_y, n_x) output matrix.
    Q : (n_x, n_x) process noise covariance, symmetric positive semi-definite.
    R : (n_y, n_y) measurement noise covariance, symmetric positive definite.
    dt : seconds per time step (used to report times in seconds).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    dt: float = 1.0
    #: Matrix square roots used to draw the noises (``Q = Q_sqrt Q_sqrt^T``).
    Q_sqrt: np.ndarray = field(init=False, repr=False)
    R_sqrt: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        A = as_matrix("A", self.A)
        n_x = A.shape[0]
        if A.shape != (n_x, n_x):
            raise ValueError(f"A must be square, got shape {A.shape}")
        B = as_matrix("B", self.B, shape=(n_x, None))
        C = as_matrix("C", self.C, shape=(None, n_x))
        n_y = C.shape[0]
        Q = as_matrix("Q", self.Q, shape=(n_x, n_x))
        R = as_matrix("R", self.R, shape=(n_y, n_y))
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "dt", positive_float("dt", self.dt))
        object.__setattr__(self, "Q_sqrt", _psd_sqrt("Q", Q, definite=False))
        object.__setattr__(self, "R_sqrt", _psd_sqrt("R", R, definite=True))

    @property
    def n_x(self) -> int:
        return self.A.shape[0]

    @property
    def n_u(self) -> int:
        return self.B.shape[1]

    @property
    def n_y(self) -> int:
        return self.C.shape[0]

    def __repr__(self) -> str:
        mats = ", ".join(f"{k}={getattr(self, k).tolist()}" for k in "ABCQR")
        return f"LinearPlant({mats}, dt={self.dt})"


def _psd_sqrt(name: str, matrix: np.ndarray, *, definite: bool) -> np.ndarray:
    if matrix.shape == (1, 1):  # a scalar plant's (every run of a population draws one): eigh's answer, cheaply
        return _scalar_sqrt(name, float(matrix[0, 0]), definite=definite)
    if not np.allclose(matrix, matrix.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name} must be symmetric, got {matrix.tolist()}")
    eigval, eigvec = np.linalg.eigh(matrix)
    tol = 1e-12 * max(1.0, float(np.abs(eigval).max()))
    if definite and eigval.min() <= tol:
        raise ValueError(f"{name} must be positive definite, got eigenvalues {eigval.tolist()}")
    if eigval.min() < -tol:
        raise ValueError(f"{name} must be positive semi-definite, got eigenvalues {eigval.tolist()}")
    root = eigvec * np.sqrt(np.clip(eigval, 0.0, None))
    root.setflags(write=False)
    return root


def _scalar_sqrt(name: str, value: float, *, definite: bool) -> np.ndarray:
    """:func:`_psd_sqrt` of a 1 x 1 matrix (finite: :func:`as_matrix` checked it), the same checks and bits:
    its eigenvalue is the entry and its eigenvector 1, so the root is ``sqrt(max(value, 0))``."""
    tol = 1e-12 * max(1.0, abs(value))
    if definite and value <= tol:
        raise ValueError(f"{name} must be positive definite, got eigenvalues {[value]}")
    if value < -tol:
        raise ValueError(f"{name} must be positive semi-definite, got eigenvalues {[value]}")
    root = np.array([[np.sqrt(max(value, 0.0))]])
    root.setflags(write=False)
    return root


def cruise_control(delta: float = 0.99, q: float = 1.0, r: float = 0.01) -> LinearPlant:
    """The paper's linearised car (Sec. VI-A): ``x_t = delta x_{t-1} + u_{t-1} + w_t``, ``y_t = x_t + v_t``.

    Parameters
    ----------
    delta : share of the speed retained per 0.1 s step, in (0, 1] (paper: 0.99). 1 is a car without drag;
        a value > 1 would speed the car up by itself (an unstable plant, not a car) and one <= 0 would stop
        or reverse it every step: build a :class:`LinearPlant` for such dynamics.
    q : process noise variance, >= 0 (paper: 1.0).
    r : measurement noise variance, > 0 (paper: 0.01).
    """
    delta = finite_float("delta", delta)
    if not 0.0 < delta <= 1.0:
        raise ValueError(f"delta must lie in (0, 1] (speed retained per step; > 1 is no car), got {delta}")
    q = finite_float("q", q)
    if q < 0:
        raise ValueError(f"q must be >= 0 (a variance), got {q}")
    r = positive_float("r", r)
    return LinearPlant(A=np.array([[delta]]), B=np.array([[1.0]]), C=np.array([[1.0]]), Q=np.array([[q]]),
                       R=np.array([[r]]), dt=CAR_DT)


@dataclass(frozen=True, eq=False)
class ProportionalController:
    """Saturated proportional controller ``u_t = clip(gain (ref - y_t), -u_max, u_max)``.

    The paper's stand-in for a human driver: it acts on the *undelayed* measurement, so the loop is open
    with respect to the attack. From step ``closed_loop_from`` on it acts on the delayed measurement instead
    (the cruise controller engaged, Fig. 1), which is where a delay attack does its damage.
    Its input inverts exactly to the undelayed measurement (``ref - u_t / gain = y_true_t`` unsaturated), an
    artefact of the literal model; :class:`HumanDriver` is the realistic family's driver.

    Parameters
    ----------
    ref : reference output (paper: 60 km/h); a scalar or one value per output.
    gain : proportional gain (paper: 1); a scalar (needs ``n_u == n_y``) or an (n_u, n_y) matrix.
    u_max : saturation level, > 0 (paper: |u| < 5).
    closed_loop_from : first step at which the controller uses the delayed measurement; None = never.
    """

    ref: float | np.ndarray = PAPER_SPEED
    gain: float | np.ndarray = 1.0
    u_max: float = PAPER_U_MAX
    closed_loop_from: int | None = None

    def __post_init__(self) -> None:
        ref = numeric_array("ref", self.ref)
        if ref.ndim > 1 or not np.all(np.isfinite(ref)):
            raise ValueError(f"ref must be a finite scalar or vector, got {self.ref!r}")
        gain = numeric_array("gain", self.gain)
        if gain.ndim not in (0, 2) or not np.all(np.isfinite(gain)):
            raise ValueError(f"gain must be a finite scalar or 2-D matrix, got {self.gain!r}")
        object.__setattr__(self, "ref", ref)
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "u_max", positive_float("u_max", self.u_max))
        if self.closed_loop_from is not None:
            integer("closed_loop_from", self.closed_loop_from, minimum=0)

    def check_plant(self, plant: LinearPlant) -> None:
        """Raise if the controller's shapes do not fit ``plant``."""
        gain, ref = np.asarray(self.gain), np.asarray(self.ref)  # arrays since __post_init__
        if gain.ndim == 0 and plant.n_u != plant.n_y:
            raise ValueError(f"a scalar gain needs n_u == n_y, got n_u={plant.n_u}, n_y={plant.n_y}")
        if gain.ndim == 2 and gain.shape != (plant.n_u, plant.n_y):
            raise ValueError(f"gain has shape {gain.shape}, expected {(plant.n_u, plant.n_y)}")
        if ref.ndim == 1 and ref.shape != (plant.n_y,):
            raise ValueError(f"ref has shape {ref.shape}, expected ({plant.n_y},)")

    def uses_delayed(self, t):
        """Whether the controller acts on the delayed measurement at step ``t`` (int or per-run array)."""
        if self.closed_loop_from is None:
            return np.zeros(np.shape(t), dtype=bool) if np.ndim(t) else False
        return np.asarray(t) >= self.closed_loop_from if np.ndim(t) else t >= self.closed_loop_from

    def act(self, y_true: np.ndarray, y_delayed: np.ndarray, t, *, delayed: np.ndarray | None = None) -> np.ndarray:
        """Control input for step ``t`` (int, or one step per run) from measurements (n_runs, n_y).

        ``delayed``: a per-run bool mask (n_runs,) of the runs that act on ``y_delayed`` (per-run closing
        steps, :class:`delay_env.core.LoopCore`), overriding :meth:`uses_delayed`; None: ``uses_delayed(t)``.
        """
        delayed = self.uses_delayed(t) if delayed is None else _run_mask(delayed, y_true.shape[0])
        y = np.where(delayed[:, None], y_delayed, y_true) if np.ndim(delayed) else (y_delayed if delayed else y_true)
        error = self.ref - y
        gain = np.asarray(self.gain)  # an array since __post_init__
        u = gain * error if gain.ndim == 0 else error @ gain.T
        return np.clip(u, -self.u_max, self.u_max)


@dataclass(frozen=True, eq=False)
class HumanDriver(ProportionalController):
    """A human driver who acts on his own lagged, noisy perception of the true speed (the realistic family).

    Open loop (before ``closed_loop_from``) the input is

        ``u_t = clip(gain (ref - z_t), -u_max, u_max)``,   ``z_t = C x_{max(t - lag, 0)} + b_t + e_t``,

    where ``z_t`` is the driver's perceived speed: the noise-free output ``C x`` seen ``lag`` steps late
    (reaction lag), plus a slowly varying estimation error ``b_t`` (stationary AR(1):
    ``b_0 = perception_bias_std n_0``, ``b_t = perception_bias_corr b_{t-1} + perception_bias_std
    sqrt(1 - perception_bias_corr^2) n_t``) and white observation noise ``e_t = perception_std n'_t``
    (``n``, ``n'`` independent standard normals, one per output). The driver never sees the (attacked)
    sensor, so the loop is open with respect to the attack, as with the paper's driver; but ``u`` is not
    an exact function of any measurement. From step ``closed_loop_from`` on the cruise controller drives:
    ``u_t = clip(cruise_gain (ref - y_t), -u_max, u_max)`` on the delivered (delayed) measurement, as the
    paper's controller does.

    The defaults are the values of ``docs/driver_model.md``: lag 0.4 s (McRuer & Jex 1967, crossover-model
    effective delay), gain 0.15 per 0.1 s step (crossover at 1.5 rad/s), observation noise 1.5 km/h
    (Kleinman, Baron & Levison 1970), estimation error 1.5 km/h persisting 20 s (Treiber, Kesting & Helbing
    2006, Physica A 360: 71-88). With the paper's car the linear loop has spectral radius 0.87 (stable up to
    gain 0.35).

    The simulator draws ``n`` and ``n'`` from the measurement stream (see :class:`delay_env.core.LoopCore`).

    Parameters
    ----------
    ref : reference output (60 km/h); a scalar or one value per output.
    gain : the driver's proportional gain per step; a scalar (needs ``n_u == n_y``) or an (n_u, n_y) matrix.
    u_max : saturation level, > 0 (the paper's 5).
    closed_loop_from : first step at which the cruise controller acts on the delayed measurement; None = never.
    lag : reaction lag in steps, >= 0 (``z_t`` sees ``C x_{t - lag}``; ``C x_0`` before ``t = lag``).
    perception_std : std of the white observation noise ``e_t``, >= 0 (km/h for the car); a scalar or one
        per output (outputs in different units).
    perception_bias_std : stationary std of the slow estimation error ``b_t``, >= 0; a scalar or one per output.
    perception_bias_corr : AR(1) coefficient of ``b_t`` per step, in [0, 1) (``exp(-dt / 20 s)``; 0: white).
    cruise_gain : gain of the cruise controller from ``closed_loop_from`` on (the paper's 1); scalar or matrix.
    """

    gain: float | np.ndarray = DRIVER_GAIN
    lag: int = DRIVER_LAG
    perception_std: float | np.ndarray = DRIVER_PERCEPTION_STD
    perception_bias_std: float | np.ndarray = DRIVER_BIAS_STD
    perception_bias_corr: float = float(np.exp(-CAR_DT / DRIVER_BIAS_TIME))
    cruise_gain: float | np.ndarray = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        integer("lag", self.lag, minimum=0)
        for name in ("perception_std", "perception_bias_std"):
            raw = getattr(self, name)
            value = numeric_array(name, raw)
            if value.ndim > 1 or not np.all(np.isfinite(value)) or np.any(value < 0):
                raise ValueError(f"{name} must be a standard deviation >= 0, a scalar or one per output, got {raw!r}")
            object.__setattr__(self, name, float(value) if value.ndim == 0 else value)
        rho = finite_float("perception_bias_corr", self.perception_bias_corr)
        if not 0.0 <= rho < 1.0:
            raise ValueError(f"perception_bias_corr must lie in [0, 1) (a stationary AR(1) coefficient), got {rho}")
        object.__setattr__(self, "perception_bias_corr", rho)
        cruise = numeric_array("cruise_gain", self.cruise_gain)
        if cruise.ndim not in (0, 2) or not np.all(np.isfinite(cruise)):
            raise ValueError(f"cruise_gain must be a finite scalar or 2-D matrix, got {self.cruise_gain!r}")
        object.__setattr__(self, "cruise_gain", cruise)

    @property
    def perception_bias_innovation_std(self) -> float | np.ndarray:
        """Std of the AR(1) innovation of ``b_t``: ``perception_bias_std sqrt(1 - perception_bias_corr^2)``."""
        return self.perception_bias_std * float(np.sqrt(1.0 - self.perception_bias_corr**2))

    def check_plant(self, plant: LinearPlant) -> None:
        """Raise if the driver's or the cruise controller's shapes do not fit ``plant``."""
        super().check_plant(plant)
        for name in ("perception_std", "perception_bias_std"):
            std = np.asarray(getattr(self, name))
            if std.ndim == 1 and std.shape != (plant.n_y,):
                raise ValueError(f"{name} has shape {std.shape}, expected a scalar or ({plant.n_y},)")
        cruise = np.asarray(self.cruise_gain)
        if cruise.ndim == 0 and plant.n_u != plant.n_y:
            raise ValueError(f"a scalar cruise_gain needs n_u == n_y, got n_u={plant.n_u}, n_y={plant.n_y}")
        if cruise.ndim == 2 and cruise.shape != (plant.n_u, plant.n_y):
            raise ValueError(f"cruise_gain has shape {cruise.shape}, expected {(plant.n_u, plant.n_y)}")

    def act(self, perceived: np.ndarray, y_delayed: np.ndarray, t, *,
            delayed: np.ndarray | None = None) -> np.ndarray:
        """Input for step ``t`` (int, or one step per run) from the driver's perception ``z_t`` and the
        delivered measurement ``y_t``, both (n_runs, n_y); ``delayed`` a per-run bool mask of the runs the
        cruise controller drives, overriding :meth:`uses_delayed` (None: ``uses_delayed(t)``)."""
        delayed = self.uses_delayed(t) if delayed is None else _run_mask(delayed, perceived.shape[0])
        u_driver = _gain_times(self.gain, self.ref - perceived)
        if np.ndim(delayed) or delayed:
            u_cruise = _gain_times(self.cruise_gain, self.ref - y_delayed)
            u = np.where(np.reshape(delayed, (-1, 1)), u_cruise, u_driver) if np.ndim(delayed) else u_cruise
        else:
            u = u_driver
        return np.clip(u, -self.u_max, self.u_max)


#: The scenario families: "paper" (the literal model of the paper's Sec. VI) and "realistic" (a
#: :class:`HumanDriver`, the sensor noise drawn after the delay channel; ``docs/driver_model.md``).
FAMILIES = ("paper", "realistic")


def family_loop(family: str, controller: ProportionalController | None = None,
                closed_loop_from: int | None = None) -> tuple[ProportionalController, bool]:
    """``(controller, noise_after_channel)`` of a scenario family.

    ``"paper"``: :class:`ProportionalController` (gain 1 on the undelayed measurement), noise before the
    channel; ``"realistic"``: :class:`HumanDriver`, noise after the channel. An explicit ``controller``
    replaces the family's (then ``closed_loop_from`` belongs inside it).
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if controller is None:
        controller = (HumanDriver if family == "realistic" else ProportionalController)(
            closed_loop_from=closed_loop_from)
    elif closed_loop_from is not None:
        raise ValueError("give closed_loop_from either directly or inside controller, not both")
    return controller, family == "realistic"


def _run_mask(delayed, n_runs: int) -> np.ndarray:
    """``delayed`` as a bool array of one flag per run."""
    mask = np.asarray(delayed)
    if mask.dtype != bool or mask.shape != (n_runs,):
        raise ValueError(f"delayed must be a bool array of shape ({n_runs},) (one flag per run), got {delayed!r}")
    return mask


def _gain_times(gain, error: np.ndarray) -> np.ndarray:
    gain = np.asarray(gain)
    return gain * error if gain.ndim == 0 else error @ gain.T


def as_state(name: str, value, n_runs: int, n_x: int) -> np.ndarray:
    """Broadcast a state given as scalar, (n_x,), (n_runs,) for n_x = 1, or (n_runs, n_x)."""
    array = numeric_array(name, value)
    if array.ndim == 1 and n_x == 1 and array.shape[0] == n_runs:
        array = array[:, None]
    try:
        array = np.broadcast_to(array, (n_runs, n_x)).copy()
    except ValueError:
        raise ValueError(f"{name} has shape {array.shape}, expected (n_runs, n_x) = {(n_runs, n_x)}") from None
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


__all__ = [
    "CAR_DT",
    "FAMILIES",
    "DRIVER_BIAS_STD",
    "DRIVER_BIAS_TIME",
    "DRIVER_GAIN",
    "DRIVER_LAG",
    "DRIVER_PERCEPTION_STD",
    "PAPER_SPEED",
    "PAPER_U_MAX",
    "HumanDriver",
    "LinearPlant",
    "ProportionalController",
    "as_state",
    "cruise_control",
    "family_loop",
]
