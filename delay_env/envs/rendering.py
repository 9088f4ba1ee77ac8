"""Rendering of the environments: per-episode step logs and a matplotlib plot of the episode so far.

An environment built with ``render_mode="rgb_array"`` or ``"human"`` logs one row per step (an env
built with ``render_mode=None``, the default, logs nothing and stays as fast as without rendering).
:class:`EpisodePlot` draws the log in three panels -- the undelayed and the delivered measurement, the
injected delay, the detector's statistic with its threshold and alarms -- off screen with matplotlib's
Agg canvas (``rgb_array``: an ``(H, W, 3)`` uint8 frame) or in a pyplot window (``human``).
Needs matplotlib (the ``plot`` or ``video`` extra); :class:`gymnasium.wrappers.RecordVideo` needs moviepy
(the ``video`` extra).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
from gymnasium.error import DependencyNotInstalled

RENDER_MODES = ["rgb_array", "human"]
#: Size of a frame in pixels (width, height); both divisible by 16, as video encoders like.
FRAME_SIZE = (640, 480)
_DPI = 80


def check_render_mode(render_mode) -> str | None:
    """``render_mode`` if it is None or one of :data:`RENDER_MODES`. Neither mode needs matplotlib or a display
    before the first frame (SB3's ``make_vec_env`` asks every env for "rgb_array" and may never render;
    gymnasium's ``check_env`` builds every declared mode); "human" without a display draws nothing, with one
    warning at its first frame (:meth:`EpisodePlot.draw`), as a headless server or CI has no window."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")
    return render_mode


def _matplotlib():
    try:
        import matplotlib
    except ImportError as err:
        raise DependencyNotInstalled("rendering needs matplotlib: pip install 'delay-attack-testbed[video]' "
                                     "(or the 'plot' extra)") from err
    return matplotlib


#: matplotlib's non-interactive backends: "human" has no window to draw in with one of them.
HEADLESS_BACKENDS = ("agg", "cairo", "pdf", "pgf", "ps", "svg", "template")


def has_display() -> bool:
    """Whether matplotlib chose an interactive backend (a window can open), warning once when not."""
    import matplotlib.pyplot as plt

    backend = str(plt.get_backend()).lower()  # resolves matplotlib's automatic choice
    if backend not in HEADLESS_BACKENDS:
        return True
    warnings.warn(f"render_mode='human' needs a display and an interactive matplotlib backend, but matplotlib "
                  f"chose the non-interactive {backend!r} (no DISPLAY, or MPLBACKEND set?): nothing is drawn; use "
                  "render_mode='rgb_array' (e.g. with gymnasium.wrappers.RecordVideo) instead", stacklevel=4)
    return False


class StepLog:
    """Rows of named floats per step for ``n_runs`` runs; restartable per run, growing as needed.

    Rows of a single env are Python tuples appended to a list (:meth:`append`, the cheapest per-step record);
    a vector env's runs (``vector=True``, any number of them) write one column of an array per step
    (:meth:`append_runs`).
    """

    def __init__(self, fields: Sequence[str], n_runs: int = 1, capacity: int = 256, *, vector: bool = False) -> None:
        self.fields, self.n_runs, self.vector = tuple(fields), n_runs, vector
        self._col = {name: i for i, name in enumerate(self.fields)}
        self.rows: list[tuple] = []
        self.data = np.full((len(self.fields), n_runs, capacity if vector else 0), np.nan)
        self.length = np.zeros(n_runs, dtype=np.int64)

    def reset_runs(self, runs: np.ndarray | None = None) -> None:
        if not self.vector:
            self.rows.clear()
        self.length[slice(None) if runs is None else runs] = 0

    def append(self, row: tuple) -> None:
        """One row (values in the order of ``fields``) of the single run."""
        self.rows.append(row)

    def append_runs(self, runs: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """One row for each of ``runs`` (indices); ``values`` arrays over all runs (missing fields: NaN)."""
        if runs.size == 0:
            return
        at = self.length[runs]
        if at.max() >= self.data.shape[2]:
            grown = np.full((*self.data.shape[:2], 2 * self.data.shape[2]), np.nan)
            grown[:, :, : self.data.shape[2]] = self.data
            self.data = grown
        for name, value in values.items():
            self.data[self._col[name], runs, at] = np.asarray(value)[runs]
        self.length[runs] += 1

    def series(self, run: int = 0) -> dict[str, np.ndarray]:
        """The episode so far of ``run``: one array per field."""
        if not self.vector:
            table = np.array(self.rows, dtype=float).reshape(-1, len(self.fields))
            return {name: table[:, i] for i, name in enumerate(self.fields)}
        n = int(self.length[run])
        return {name: self.data[i, run, :n].copy() for i, name in enumerate(self.fields)}


class EpisodePlot:
    """Three panels of an episode: measurements, injected delay, detector statistic (+ alarms).

    The figure is made at the first :meth:`draw` and reused. Off screen, the axes, ticks and labels are
    drawn once into a background that each frame restores before drawing only the data (blitting). The
    limits are a function of the data alone (the same episode gives the same frame; see ``scale_with``): the
    time axis spans
    ``64 * 2**k`` steps (up to the horizon), doubling as the episode goes on, and the y limits are the
    data's range (+5 %) rounded out to a coarse grid, so they change rarely; only then is the background
    redrawn. Pickling drops the figure; it is made again when needed.

    Parameters
    ----------
    render_mode : "rgb_array" (off-screen Agg canvas, :meth:`draw` returns the frame) or "human"
        (a pyplot window, :meth:`draw` returns None).
    title : figure title (the env id).
    dt : seconds per step (the time axis is in seconds).
    horizon : steps per episode (the longest time axis).
    fps : frames per second of the human window (it pauses 1 / fps after each frame).
    """

    def __init__(self, render_mode: str, title: str, dt: float, horizon: int, fps: float = 10.0) -> None:
        self.render_mode, self.title, self.dt, self.horizon, self.fps = render_mode, title, dt, horizon, fps
        self._fig = None
        self.headless: bool | None = None  # human mode: whether no window can open (known at the first frame)

    def __getstate__(self) -> dict:
        return ({key: value for key, value in self.__dict__.items() if not key.startswith("_")}
                | {"_fig": None, "headless": None})  # the display is the unpickling machine's

    def _make(self, agent: bool, detector: bool) -> None:
        width, height = FRAME_SIZE[0] / _DPI, FRAME_SIZE[1] / _DPI
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            fig = plt.figure(figsize=(width, height), dpi=_DPI)
        else:
            _matplotlib()
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            fig = Figure(figsize=(width, height), dpi=_DPI)
            FigureCanvasAgg(fig)
        moving = {"animated": self.render_mode == "rgb_array"}  # blitted artists, not in the background
        ax_y, ax_d, ax_s = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": (2, 1, 1.4)})
        self._y_true, = ax_y.plot([], [], color="0.6", lw=1.0, label="undelayed", **moving)
        self._y, = ax_y.plot([], [], color="C0", lw=1.2, label="delivered", **moving)
        ax_y.set_ylabel("measurement")
        ax_y.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
        self._delay, = ax_d.plot([], [], color="C3", lw=1.2, drawstyle="steps-post", **moving)
        ax_d.set_ylabel("delay, steps")
        self._stat, = ax_s.plot([], [], color="C2", lw=1.2, label="statistic", **moving)
        self._threshold = ax_s.axhline(np.nan, color="k", ls="--", lw=0.8, label="threshold", **moving)
        self._alarms, = ax_s.plot([], [], ls="none", marker="v", ms=7, color="C3", label="detector alarm",
                                  **moving)
        self._agent, = ax_s.plot([], [], ls="none", marker="x", ms=8, mew=2, color="C1", label="agent alarm",
                                 **moving)
        ax_s.set_ylabel("statistic")
        ax_s.set_xlabel("time, s")
        # the legend names only what this episode draws: a detector's lines, the agent's alarms
        handles = ([self._stat, self._threshold, self._alarms] if detector else []) + ([self._agent] if agent else [])
        if handles:
            ax_s.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
        self._no_detector = ax_s.text(0.5, 0.5, "no detector", transform=ax_s.transAxes, ha="center",
                                      va="center", color="0.5")
        self._onsets = [ax.axvline(np.nan, color="C3", ls=":", lw=1.0, **moving) for ax in (ax_y, ax_d, ax_s)]
        self._head = fig.text(0.5, 0.975, self.title, ha="center", va="top", fontsize=10, **moving)
        fig.subplots_adjust(left=0.1, right=0.8, top=0.93, bottom=0.09, hspace=0.12)
        self._axes, self._fig = (ax_y, ax_d, ax_s), fig
        self._limits: list[tuple[float, float] | None] = [None, None, None]
        self._span = 0
        self._artists = (self._y_true, self._y, self._delay, self._stat, self._threshold, self._alarms,
                         self._agent, *self._onsets, self._head)
        self._background = None

    def _fit(self, k: int, *arrays) -> None:
        """Set the y limits of panel ``k`` for ``arrays``: their range +5 %, rounded out to multiples of a
        1-2-5 step of at least a quarter of the range; a change redraws the background."""
        values = np.concatenate([np.ravel(a) for a in arrays if a is not None] or [np.zeros(0)]).astype(float)
        values = values[np.isfinite(values)]
        if values.size == 0:
            limits = (0.0, 1.0)
        else:
            low, high = float(values.min()), float(values.max())
            span = max(high - low, 1e-3 * max(abs(low), abs(high)), 1e-6)
            low, high = low - 0.05 * span, high + 0.05 * span
            magnitude = 10.0 ** np.floor(np.log10(span / 4))
            step = next(m * magnitude for m in (1, 2, 5, 10) if m * magnitude >= span / 4)
            limits = (float(np.floor(low / step) * step), float(np.ceil(high / step) * step))
        if limits != self._limits[k]:
            self._limits[k] = limits
            self._axes[k].set_ylim(*limits)
            self._background = None

    def draw(self, steps: dict[str, np.ndarray], *, onset: int = -1, threshold: float | None = None,
             detector: str | None = None, scale_with: Sequence[dict[str, np.ndarray]] = ()) -> np.ndarray | None:
        """Draw the episode so far and return the frame (rgb_array) or show it (human).

        ``steps``: arrays ``t`` (step), ``y_true``, ``delivered``, ``delay`` and optionally ``statistic``,
        ``alarm`` (the detector's), ``agent_alarm`` (DelayDetect's action); ``onset`` the attack onset step
        (-1: none yet); ``threshold`` the detector's; ``detector`` its name for the title; ``scale_with``
        other episodes the axes' limits also cover (a vector env's sub-envs share one scale).
        """
        if self.render_mode == "human" and self.headless is None:
            _matplotlib()
            self.headless = not has_display()
        if self.headless:
            return None
        if self._fig is None:
            self._make(agent="agent_alarm" in steps, detector=steps.get("statistic") is not None)
        group = [steps, *scale_with]
        last = max(int(s["t"][-1]) if s["t"].size else 0 for s in group)
        span = min(64 * 2 ** max(0, int(np.ceil(np.log2((last + 1) / 64)))), self.horizon)
        if span != self._span:
            self._span = span
            self._axes[0].set_xlim(0.0, span * self.dt)
            self._background = None
        time = steps["t"] * self.dt
        stat = steps.get("statistic")
        self._y_true.set_data(time, steps["y_true"])
        self._y.set_data(time, steps["delivered"])
        self._delay.set_data(time, steps["delay"])
        self._stat.set_data(time if stat is not None else [], stat if stat is not None else [])
        self._threshold.set_ydata([np.nan if threshold is None else threshold] * 2)
        for line, key in ((self._alarms, "alarm"), (self._agent, "agent_alarm")):
            flags = steps.get(key)
            hit = np.zeros(time.size, dtype=bool) if flags is None else flags > 0.5
            line.set_data(time[hit], stat[hit] if stat is not None else np.zeros(hit.sum()))
        seen = onset >= 0 and time.size > 0 and onset <= steps["t"][-1]
        for line in self._onsets:
            line.set_xdata([onset * self.dt if seen else np.nan] * 2)
        self._fit(0, *(s[key] for s in group for key in ("y_true", "delivered")))
        self._fit(1, *(s["delay"] for s in group), [0.0, 1.0])
        self._fit(2, *(s.get("statistic") for s in group), threshold, [0.0, 1.0] if stat is None else None)
        no_detector = stat is None and "agent_alarm" not in steps
        if self._no_detector.get_visible() != no_detector:
            self._no_detector.set_visible(no_detector)
            self._background = None
        parts = [self.title, f"t = {time[-1] if time.size else 0.0:.1f} s"]
        parts.append(f"delay {int(steps['delay'][-1]) if time.size else 0} steps")
        if detector is not None:
            parts.append(f"detector {detector}")
        self._head.set_text("   ".join(parts))
        canvas = self._fig.canvas
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            canvas.draw_idle()
            plt.pause(1.0 / self.fps)
            return None
        if self._background is None:
            canvas.draw()  # axes, ticks, labels; the animated artists are left out
            self._background = canvas.copy_from_bbox(self._fig.bbox)
        canvas.restore_region(self._background)
        for artist in self._artists:
            (self._fig if artist.axes is None else artist.axes).draw_artist(artist)
        return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()

    def close(self) -> None:
        if self._fig is not None and self.render_mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = None
