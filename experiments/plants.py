"""The plant zoo's documentation pages: per plant its model, parameters, source, what a delay does to its
closed loop, and a trajectory under attack.

    python -m experiments.plants [--seed 0] [--out docs] [--board results/plant_board/leaderboard.json]

Per plant (``delay_env.PLANTS``) writes ``<out>/plants/<name>.md`` and ``<out>/figures/plants/<name>.png``,
and ``<out>/plants/index.md`` with the summary table. The numbers come from the model: spectral radii,
the smallest constant delay that destabilises the closed loop (controller on the delivered measurement),
the stationary output spread and one step's output change against the sensor noise (how visible a delay
is). The figure: one realistic-family run, the same constant delay (the destabilising one, at most
:data:`FIGURE_DELAY` steps) from a third of the horizon, with the loop open (the operator drives) and closed (the
controller acts on the delayed measurement), and the IMM detector's nominal probability (N = 10, the
paper's p1, pi0 and xi) on each. With ``--board``, also ``<out>/plants/board.md``: the ranking across plants
and the calibrated ADDs against the bound, from a leaderboard run on several plants.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import scipy.linalg

from delay_env import StepDelay, paper, simulate
from delay_env.arguments import command_parser, non_negative_int, provenance, run_command
from delay_env.plants import PLANTS, PlantModel
from delay_env.plotting import pyplot, save_figure
from detectors import IMMDelayDetector

#: Steps of the figure's run, its largest delay (steps), and the largest delay searched for the destabilising one.
STEPS = 600
FIGURE_DELAY = 20
MAX_SEARCH = 200


def closed_loop_matrix(model: PlantModel, gain: np.ndarray, delay: int) -> np.ndarray:
    """State matrix of ``x+ = A x + B gain (ref - C x_{t - delay})`` on ``(x_t, ..., x_{t - delay})``."""
    p, n = model.plant, model.plant.n_x
    M = np.zeros((n * (delay + 1), n * (delay + 1)))
    M[:n, :n] = p.A
    M[:n, delay * n:] -= p.B @ gain @ p.C
    for k in range(1, delay + 1):
        M[k * n:(k + 1) * n, (k - 1) * n:k * n] = np.eye(n)
    return M


def spectral_radius(M: np.ndarray) -> float:
    return float(np.abs(np.linalg.eigvals(M)).max())


def critical_delay(model: PlantModel) -> int | None:
    """The smallest constant delay (steps) at which the controller's loop is unstable (None: none up to
    :data:`MAX_SEARCH`)."""
    return next((d for d in range(MAX_SEARCH + 1) if spectral_radius(closed_loop_matrix(model, model.gain, d)) >= 1),
                None)


def output_visibility(model: PlantModel) -> tuple[np.ndarray, np.ndarray]:
    """Per output: the stationary std of ``C x`` and the std of its one-step change in the controller's
    closed loop without delay (noise-free output; sensor noise enters through the controller)."""
    p = model.plant
    closed = p.A - p.B @ model.gain @ p.C
    noise = p.Q + p.B @ model.gain @ p.R @ model.gain.T @ p.B.T
    P = scipy.linalg.solve_discrete_lyapunov(closed, noise)
    step = (closed - np.eye(p.n_x)) @ P @ (closed - np.eye(p.n_x)).T + p.Q
    return np.sqrt(np.diag(p.C @ P @ p.C.T)), np.sqrt(np.diag(p.C @ step @ p.C.T))


def matrix_text(name: str, M: np.ndarray) -> str:
    rows = "\n".join("  " + "".join(f"{v:>12.5g}" for v in row) for row in np.atleast_2d(M))
    return f"{name} =\n{rows}"


def trajectory_figure(model: PlantModel, delay: int, seed: int, path: Path, spread: np.ndarray) -> dict:
    """Simulate the open- and closed-loop runs under ``delay`` and draw them (outputs scaled by their
    stationary std ``spread``); returns the first alarm step after the onset of each (None: none)."""
    p, onset = model.plant, STEPS // 3
    runs, alarms = {}, {}
    detector = IMMDelayDetector(p, **paper.IMM)
    for label, closed in (("loop open (operator drives)", None), ("loop closed (controller on the sensor)", 0)):
        with np.errstate(over="ignore", invalid="ignore"):
            traj = simulate(p, model.controller("realistic", closed), StepDelay(delay, onset), 1, STEPS, seed,
                            x0=model.x0, noise_after_channel=True)
        failed = np.flatnonzero(model.failed(traj.x[0]))
        end = int(failed[0]) + 1 if failed.size else STEPS
        statistic = detector.run(traj.u[:, :end], traj.y[:, :end]).statistic[0]
        alarm = np.flatnonzero((statistic <= detector.threshold) & (np.arange(end) >= onset))
        runs[label] = (traj, end, statistic)
        alarms[label] = int(alarm[0]) if alarm.size else None
    plt = pyplot()
    if plt is None:
        return alarms
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for column, (label, (traj, end, statistic)) in enumerate(runs.items()):
        t = np.arange(end) * p.dt
        top, middle, bottom = axes[:, column]
        for k, name in enumerate(model.output_names):
            top.plot(t, (traj.y_true[0, :end, k] - model.ref[k]) / spread[k], lw=0.7, label=name)
        top.set(title=label, ylabel="(y - ref) / stationary std")
        middle.plot(t, traj.u[0, :end], lw=0.7, label=list(model.input_names))
        middle.set(ylabel=model.input_names[0] if model.plant.n_u == 1 else "inputs")
        bottom.plot(t, statistic, lw=0.7)
        bottom.axhline(detector.threshold, color="red", lw=0.8)
        bottom.set(ylabel=r"IMM $\pi^0_t$", xlabel="time [s]", ylim=(0, 1))
        for ax in (top, middle, bottom):
            ax.axvline(onset * p.dt, color="k", lw=0.8)
        if end < STEPS:
            top.axvline(t[-1], color="red", ls="--", lw=0.8, label="plant failed")
        top.legend(fontsize=7, loc="best")
    fig.suptitle(f"{model.name}: constant delay {delay} steps ({delay * p.dt:g} s) from {onset * p.dt:g} s "
                 f"(realistic family, seed {seed})", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(plt, fig, path, dpi=90)
    return alarms


def page(model: PlantModel, facts: dict, command: str) -> str:
    p = model.plant
    critical = facts["critical"]
    lines = [f"# Plant: `{model.name}`", "", f"{model.description}. Source: {model.source}.", "",
             f"`gym.make(\"DelayAttack-v0\", plant=\"{model.name}\")`, `delay_env.PLANTS[\"{model.name}\"]()`; "
             f"generated by `{command}`.", "", "## Model", "",
             f"Sampling time {p.dt:g} s; states: {', '.join(model.state_names)}; outputs: "
             f"{', '.join(model.output_names)}; inputs: {', '.join(model.input_names)}.", "", "```text",
             *(matrix_text(k, getattr(p, k)) for k in "ABCQR"), "```", "",
             "## Loop", "",
             f"- controller (paper family; the realistic family's after the loop closes): `u = clip(gain (ref - y), "
             f"-{model.u_max:g}, {model.u_max:g})`, gain = `{np.round(model.gain, 4).tolist()}`, ref = "
             f"`{model.ref.tolist()}`;",
             f"- realistic family's operator: gain `{np.round(model.operator_gain, 4).tolist()}`, lag "
             f"{model.operator_lag} steps, perception noise `{model.perception_std.tolist()}`, slow error "
             f"`{model.perception_bias_std.tolist()}` persisting {model.perception_bias_time:g} s;",
             f"- initial state x0 = `{np.round(model.x0, 5).tolist()}`"
             + ("" if model.failure_bound is None else
                f"; the plant fails (the episode ends) when |C x - ref| exceeds `{model.failure_bound.tolist()}`")
             + ".", "", "## What a delay does", "",
             f"- spectral radius of A: {facts['rho_open']:.4f} ({'unstable' if facts['rho_open'] > 1 else 'stable'} "
             f"open loop); of the controller's loop: {facts['rho_closed']:.4f};",
             ("- no constant delay up to {MAX_SEARCH} steps destabilises the closed loop;" if critical is None else
              f"- the smallest constant delay that destabilises the closed loop: **{critical} steps "
              f"({critical * p.dt:g} s)** (spectral radius of the delayed loop >= 1);"),
             "- per output, stationary std / std of one step's change / sensor noise std: "
             + "; ".join(f"{name}: {a:.3g} / {b:.3g} / {c:.3g}" for name, a, b, c in
                         zip(model.output_names, facts["spread"], facts["step"], np.sqrt(np.diag(p.R)), strict=True))
             + " (a delay of d steps shifts the delivered output by about sqrt(d) one-step changes).", "",
             f"![{model.name} under a constant delay](../figures/plants/{model.name}.png)", "",
             f"The figure: a constant delay of {facts['delay']} steps from {STEPS // 3 * p.dt:g} s in one run of the "
             "realistic family. Open loop, the operator does not see the delayed sensor: the loop is unaffected "
             "and only a detector can tell. Closed loop, the controller acts on the delayed measurement. First "
             "IMM alarm after the onset: "
             + "; ".join(f"{label}: {'none' if step is None else f'{(step - STEPS // 3) * p.dt:.2f} s'}"
                         for label, step in facts["alarms"].items()) + "."]
    return "\n".join(lines) + "\n"


RANKING_FIGURE = "figures/plants/ranking.png"


def ranking_figure(ranking: dict, path: Path) -> None:
    """Mean rank across plants per detector, with its 95 % bootstrap interval (1 = fastest)."""
    ranked = ranking["ranked"]
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 0.35 * len(ranked) + 1.2), layout="constrained")
    y = np.arange(len(ranked))[::-1]
    mean = np.array([r["mean_rank"] for r in ranked])
    ax.errorbar(mean, y, xerr=[mean - [r["low"] for r in ranked], [r["high"] for r in ranked] - mean], fmt="o",
                capsize=3)
    ax.set_yticks(y, [r["detector"] for r in ranked])
    ax.set_xlabel("mean rank by calibrated ADD [95 % interval] (1 = fastest)")
    ax.set_title(f"Across {len(ranking['plants'])} plants x attacked scenarios ({ranking['family']} family)",
                 fontsize=9)
    save_figure(plt, fig, path, dpi=100)


def board_page(board: dict, source: Path) -> str:
    """``docs/plants/board.md`` from a leaderboard JSON run on several plants: the ranking across plants
    and, per plant, the calibrated detectors' ADD against the bound."""
    from experiments.board.report import display_name, group_of, is_sentinel, ranking_lines

    rows, meta = board["rows"], board["meta"]
    ranked = meta.get("ranking", {}).get("ranked", [])
    lines = ["# The detectors on every plant", ""]
    if ranked:
        first, last = ranked[0], ranked[-1]
        lines += [f"**Finding.** Across the {len(meta['ranking']['plants'])} plants of the zoo "
                  f"({meta['ranking']['family']} family, every detector at its calibrated threshold), "
                  f"`{first['detector']}` is the fastest (mean rank {first['mean_rank']:.2f} "
                  f"[{first['low']:.2f}, {first['high']:.2f}]) and `{last['detector']}` the slowest "
                  f"({last['mean_rank']:.2f} [{last['low']:.2f}, {last['high']:.2f}]). ADD (Def. 2) in seconds, "
                  "'>=' where more than 5 % of the attacked runs are censored (never detected within the horizon); "
                  "the bound is the asymptotic reference log(gamma)/I of an oracle that knows the onset (not a "
                  "lower bound: finite-threshold detectors can beat it); 'best / bound' is the fastest ranked "
                  "detector's ADD over the bound.", "",
                  f"![Mean rank across plants, with its 95 % interval](../{RANKING_FIGURE})", ""]
    lines += ranking_lines(meta.get("ranking", {}))
    provenance_box = ['!!! info "Provenance"', "",
                      f"    Generated by `python -m experiments.plants --board {source}` (its calibrated and reference "
                      f"rows are in `docs/data/plant_board.json`) from the board of `{meta['command']}` "
                      f"({meta['runs']} runs per scenario, {meta['calibration_runs']} calibration runs, false-alarm "
                      f"budget {meta['fa_budget']:.0%}, suite v{meta['suite_version']}).", ""]
    order = {name: k for k, name in enumerate(PLANTS)}
    for group in sorted(dict.fromkeys(group_of(r) for r in rows),
                        key=lambda g: order.get(next(r["plant"] for r in rows if group_of(r) == g), 0)):
        mine = [r for r in rows if group_of(r) == group]
        scenarios = list(dict.fromkeys(r["scenario"] for r in mine if r["attacked_runs"]))
        calibrated = [r for r in mine if r["variant"] == "calibrated" and r["status"] == "ok"]
        names = list(dict.fromkeys(display_name(r) for r in calibrated))
        cell = {(display_name(r), r["scenario"]): r for r in calibrated}
        bound = {r["scenario"]: r for r in mine if r["detector"] == "bound"}
        pfa = {display_name(r): r for r in calibrated if r["scenario"] == "no-attack"}
        lines += [f"## {group}", "", "| detector | PFA no-attack [95% CI] | " + " | ".join(scenarios) + " |",
                  "| --- | --- |" + " --- |" * len(scenarios)]
        for name in names:
            r0 = pfa.get(name)
            shown = "--" if r0 is None else f"{r0['pfa']:.3f} [{r0['pfa_low']:.3f}, {r0['pfa_high']:.3f}]"
            values = []
            for s in scenarios:
                r = cell.get((name, s))
                values.append("FAILED" if r is None or r["add_s"] is None else
                              f"{'>= ' if r['add_is_lower_bound'] else ''}{r['add_s']:.2f}")
            lines.append(f"| {name} | {shown} | " + " | ".join(values) + " |")
        lines.append("| bound | -- | " + " | ".join("--" if bound.get(s) is None or bound[s]["add_s"] is None
                                                   else f"{bound[s]['add_s']:.2f}" for s in scenarios) + " |")
        ratios = []
        for s in scenarios:
            ranked = [r for r in calibrated if r["scenario"] == s and not is_sentinel(r) and r["add_s"] is not None]
            best = min(ranked, key=lambda r: r["add_s"], default=None)
            b = bound.get(s, {}).get("add_s")
            ratios.append("--" if best is None or not b else
                          f"{'>= ' if best['add_is_lower_bound'] else ''}{best['add_s'] / b:.1f} x")
        lines += ["| best / bound | -- | " + " | ".join(ratios) + " |", ""]
        below = [s for s, text in zip(scenarios, ratios, strict=True) if text.startswith("0.")]
        if below:
            lines += [f"Below 1 on {', '.join(below)}: the bound is asymptotic (log gamma / I, the oracle's first "
                      "passage); where detection takes a few steps it is an approximation, not a strict floor.", ""]
        failed = sorted({display_name(r) for r in mine if r["status"] != "ok" and r["variant"] != "reference"})
        if failed:
            lines += ["Failed here: " + "; ".join(
                f"{name}: {next(r['error'] for r in mine if display_name(r) == name and r['status'] != 'ok')}"
                for name in failed), ""]
    return "\n".join(lines + provenance_box).rstrip() + "\n"


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.plants")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="seed of the figures' runs")
    parser.add_argument("--out", type=Path, default=Path("docs"),
                        help="documentation folder: writes plants/*.md and figures/plants/*.png there")
    parser.add_argument("--board", type=Path, default=None,
                        help="a leaderboard.json of several plants (python -m experiments.leaderboard "
                             "--all-plants): also writes plants/board.md from it")
    args = parser.parse_args(argv)
    if args.board is not None and not args.board.is_file():
        parser.error(f"--board: {args.board} is not a file")
    command = provenance("experiments.plants", argv)
    start = time.perf_counter()
    (args.out / "plants").mkdir(parents=True, exist_ok=True)
    rows = ["# Plant zoo", "", "Every plant of `delay_env.PLANTS`, with its page. Generated by "
            f"`{command}`. The detectors on every plant, ranked across them: [the plant board](board.md).", "",
            "| plant | states / outputs / inputs | dt [s] | destabilising delay | source |",
            "| --- | --- | --- | --- | --- |"]
    for name, factory in PLANTS.items():
        model = factory()
        p = model.plant
        critical = critical_delay(model)
        delay = min(critical or FIGURE_DELAY, FIGURE_DELAY)
        spread, step = output_visibility(model)
        facts = {"critical": critical, "delay": delay, "rho_open": spectral_radius(p.A),
                 "rho_closed": spectral_radius(closed_loop_matrix(model, model.gain, 0)), "spread": spread,
                 "step": step,
                 "alarms": trajectory_figure(model, delay, args.seed, args.out / "figures" / "plants" / f"{name}.png",
                                             spread)}
        (args.out / "plants" / f"{name}.md").write_text(page(model, facts, command))
        shown = "none" if critical is None else f"{critical} steps ({critical * p.dt:g} s)"
        rows.append(f"| [`{name}`]({name}.md) | {p.n_x} / {p.n_y} / {p.n_u} | {p.dt:g} | {shown} | {model.source} |")
        print(f"{name:>20}: n_x {p.n_x}, n_y {p.n_y}, dt {p.dt:g} s, destabilising delay {shown}")
    (args.out / "plants" / "index.md").write_text("\n".join(rows) + "\n")
    if args.board is not None:
        board = json.loads(args.board.read_text())
        kept = {"meta": {k: v for k, v in board["meta"].items() if k != "curves"},
                "rows": [r for r in board["rows"] if r["variant"] in ("calibrated", "reference")]}
        (args.out / "data").mkdir(parents=True, exist_ok=True)
        data = args.out / "data" / "plant_board.json"
        data.write_text(json.dumps(kept, indent=1, sort_keys=True) + "\n")
        if kept["meta"].get("ranking", {}).get("ranked"):
            ranking_figure(kept["meta"]["ranking"], args.out / RANKING_FIGURE)
        (args.out / "plants" / "board.md").write_text(board_page(kept, args.board))
        print(f"wrote {args.out / 'plants' / 'board.md'} and {data} (the board's calibrated and reference rows)")
    print(f"wrote {args.out / 'plants'} and {args.out / 'figures' / 'plants'} in {time.perf_counter() - start:.1f} s")
    print("command: " + command)


if __name__ == "__main__":
    run_command(main)
