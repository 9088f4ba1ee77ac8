"""Bad input fails early and clearly: CLI usage errors (exit 2, naming the flag), complete help texts, the full
provenance line, Ctrl-C, constructors that name the bad field, divergence and overflow errors, memory checks."""

from __future__ import annotations

import argparse
import functools
import importlib
import inspect
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import delay_env.validation as checks
from agents.policies import RandomAttacker, ScriptedAttacker
from delay_env import (
    LinearPlant,
    NoAttack,
    ProportionalController,
    StepDelay,
    cruise_control,
    simulate,
    simulate_stream,
)
from delay_env.arguments import provenance, run_command
from detectors import (
    ChiSquareDetector,
    CUSUMDetector,
    IMMDelayDetector,
    MultipleHypothesisDetector,
    ShiryaevDelayDetector,
)

ROOT = Path(__file__).resolve().parents[1]
PLANT = cruise_control()
BASELINES = (ChiSquareDetector, CUSUMDetector, MultipleHypothesisDetector, ShiryaevDelayDetector)

#: Every command except the leaderboard (tested in test_leaderboard.py), as importable modules.
COMMANDS = ("experiments.table1", "experiments.p1_sweep", "experiments.roc", "experiments.trajectory",
            "experiments.attack_level", "experiments.readings_report", "experiments.demo",
            "experiments.stress_test", "experiments.bench_detector", "experiments.bench_envs",
            "experiments.bench_training", "experiments.fa_bound", "experiments.fit_readings", "agents.train",
            "agents.evaluate")


def usage_error(capsys, module: str, argv: list[str]) -> str:
    """Run ``module.main(argv)``; assert a usage error (exit status 2) and return its error line."""
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if ": error: " in line]
    assert len(lines) == 1, err  # one line says what is wrong
    return lines[0]


# ------------------------------------------------------------------------------------------------ CLIs
@pytest.mark.parametrize(("module", "argv", "flag"), [
    ("experiments.table1", ["--runs", "0"], "--runs"),
    ("experiments.table1", ["--runs", "-5"], "--runs"),
    ("experiments.table1", ["--runs", "many"], "--runs"),
    ("experiments.table1", ["--seed", "-1"], "--seed"),
    ("experiments.p1_sweep", ["--runs", "0"], "--runs"),
    ("experiments.roc", ["--runs", "-5"], "--runs"),
    ("experiments.trajectory", ["--seed", "-2"], "--seed"),
    ("experiments.attack_level", ["--runs", "0"], "--runs"),
    ("experiments.readings_report", ["--runs", "0"], "--runs"),
    ("experiments.demo", ["--runs", "0"], "--runs"),
    ("experiments.demo", ["--delay", "0"], "--delay"),
    ("experiments.demo", ["--horizon-s", "nan"], "--horizon-s"),
    ("experiments.demo", ["--onset-s", "300", "--horizon-s", "200"], "--onset-s"),
    ("experiments.stress_test", ["--episodes", "0"], "--episodes"),
    ("experiments.stress_test", ["--timesteps", "0"], "--timesteps"),
    ("experiments.stress_test", ["--detector", "imm", "--detector", "nope"], "--detector"),
    ("experiments.stress_test", ["--detectors", "imm", "nope"], "--detector"),
    ("experiments.bench_detector", ["--runs", "0"], "--runs"),
    ("experiments.bench_detector", ["--steps", "1"], "--steps"),
    ("experiments.bench_envs", ["--num-envs", "0"], "--num-envs"),
    ("experiments.bench_training", ["--timesteps", "0"], "--timesteps"),
    ("agents.train", ["--timesteps", "0"], "--timesteps"),
    ("agents.train", ["--detector-kwargs", "{bad json"], "--detector-kwargs"),
    ("agents.train", ["--detector-kwargs", "[1, 2]"], "--detector-kwargs"),
    ("agents.train", ["--detector-kwargs", '{"bogus": 1}'], "--detector-kwargs"),
    ("agents.train", ["--detector", "nope"], "--detector"),
    ("agents.train", ["--hyperparams", "no/such/file.yml"], "--hyperparams"),
    ("agents.evaluate", ["no/such/model.zip"], "model"),
    ("agents.evaluate", ["model.zip", "--episodes", "0"], "--episodes"),
    ("agents.evaluate", ["model.zip", "--detector-kwargs", "{bad json"], "--detector-kwargs"),
])
def test_bad_arguments_are_usage_errors_naming_the_flag(capsys, module, argv, flag):
    line = usage_error(capsys, module, argv)
    assert f"argument {flag}" in line, line
    assert line.startswith(f"python -m {module}: error: ")


def test_the_console_script_names_the_subcommand_in_its_errors(capsys):
    from experiments import cli

    for argv in (["table1", "--runs", "0"], ["nope"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "delay-attack table1: error: argument --runs: must be >= 1, got 0" in err
    assert "delay-attack: error: argument command: invalid choice: 'nope'" in err


def test_every_command_is_a_subcommand_whose_help_names_it(capsys):
    """Every module of experiments/ and agents/ with a ``main`` is a ``delay-attack`` subcommand, and its
    ``--help`` says the name it was called by."""
    from experiments import cli

    modules = {".".join(path.relative_to(ROOT).with_suffix("").parts)
               for package in ("experiments", "agents") for path in (ROOT / package).rglob("*.py")
               if re.search(r"^def main\(", path.read_text(), re.M)} - {"experiments.cli"}
    by_module = {module: name for name, (module, _) in cli.COMMANDS.items()}
    assert modules == set(by_module), modules ^ set(by_module)
    for name in sorted(by_module.values()):
        with pytest.raises(SystemExit) as exit_info:
            cli.main([name, "--help"])
        assert exit_info.value.code == 0, name
        assert capsys.readouterr().out.startswith(f"usage: delay-attack {name} "), name


def test_progress_bars_stay_off_a_piped_log(tmp_path):
    """Without --no-progress, a command whose output goes to a pipe (CI, a log file) writes no bar lines."""
    done = subprocess.run([sys.executable, "-m", "experiments.leaderboard", "--runs", "20", "--calibration-runs", "20",
                           "--family", "paper", "--scenario", "table1", "--detector", "cusum", "--workers", "1",
                           "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "\r" not in done.stderr and "task/s" not in done.stderr, done.stderr[-2000:]
    # instead of a bar, a plain line per phase (at most one a minute while it runs)
    assert re.search(r"^scenarios: (\d+)/\1 tasks \(0 from the cache\), \d+ s$", done.stderr, re.M), done.stderr


def test_a_piped_log_gets_progress_lines_with_an_estimate_of_the_rest(capsys):
    from experiments.board.scheduling import LogLines

    log = LogLines("attackers", total=10, cached=4, every_s=0.0)
    log.update(6)
    log.update(10)
    first, last = capsys.readouterr().err.splitlines()
    assert re.fullmatch(r"attackers: 6/10 tasks \(4 from the cache\), \d+ s, about \d+ s left", first), first
    assert re.fullmatch(r"attackers: 10/10 tasks \(4 from the cache\), \d+ s", last), last


def parser_of(module: str, monkeypatch) -> argparse.ArgumentParser:
    """The parser a command's ``main`` builds (captured at ``parse_args``, before any work)."""
    captured = []

    def capture(self, args=None, namespace=None):
        captured.append(self)
        raise SystemExit(0)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    with pytest.raises(SystemExit):
        importlib.import_module(module).main([])
    monkeypatch.undo()
    return captured[0]


@pytest.mark.parametrize("module", [*COMMANDS, "experiments.cli"])
def test_help_is_complete_and_shows_the_defaults(module, monkeypatch):
    parser = parser_of(module, monkeypatch)
    assert issubclass(parser.formatter_class, argparse.ArgumentDefaultsHelpFormatter)
    doc = importlib.import_module(module).__doc__
    description = " ".join(parser.description.split())
    assert description == " ".join(doc.strip().split("\n\n")[0].split())  # the whole first paragraph
    assert description.endswith((".", ")")), description
    for action in parser._actions:
        assert action.help and action.help.strip(), f"{module}: {action.option_strings or action.dest} has no help"
    text = " ".join(parser.format_help().split())
    for action in parser._actions:  # every real default is shown
        if action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
            assert f"(default: {action.default})" in text, (module, action.dest)


@pytest.mark.parametrize("module", COMMANDS)
def test_every_command_stops_on_ctrl_c_with_one_line(module):
    source = (ROOT / (module.replace(".", "/") + ".py")).read_text()
    entry = source.split('if __name__ == "__main__":', 1)[1]
    assert "run_command(main" in entry  # no traceback on Ctrl-C


def test_run_command_turns_ctrl_c_into_exit_130(capsys):
    def interrupted(argv):
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as exit_info:
        run_command(interrupted, [], note="nothing written")
    assert exit_info.value.code == 130
    assert capsys.readouterr().err == "interrupted (Ctrl-C); nothing written\n"


@pytest.mark.skipif(os.name != "posix", reason="SIGINT delivery")
def test_ctrl_c_in_a_running_command_exits_130_without_traceback(tmp_path):
    # the console script's entry point, mid-way through a Monte Carlo run (its progress bar has started; the
    # bar is drawn on a terminal only, so stderr is a pseudo-terminal here)
    import fcntl
    import struct
    import termios

    master, terminal = os.openpty()
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a window tqdm can draw in
    process = subprocess.Popen(
        [sys.executable, "-m", "experiments.cli", "table1", "--runs", "20000", "--out", str(tmp_path)],
        cwd=ROOT, stderr=terminal, stdout=subprocess.DEVNULL,
        preexec_fn=functools.partial(signal.signal, signal.SIGINT, signal.SIG_DFL))  # even if run from `cmd &`
    os.close(terminal)
    seen = b""
    try:
        while b"%" not in seen:  # tqdm's bar ("  0%|"): main is running
            chunk = _read_terminal(master)
            assert chunk, f"the command ended before its progress bar: {seen!r}"
            seen += chunk
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)
        while chunk := _read_terminal(master):
            seen += chunk
    finally:
        process.kill()
        os.close(master)
    err = seen.decode(errors="replace").replace("\r\n", "\n")
    assert process.returncode == 130, err
    assert "Traceback" not in err
    assert err.rstrip().splitlines()[-1].startswith("interrupted (Ctrl-C); "), repr(err[-500:])
    assert not list(tmp_path.iterdir())  # nothing half-written


def _read_terminal(fd: int) -> bytes:
    """What a pseudo-terminal's program wrote since the last read (b"" once it has exited)."""
    try:
        return os.read(fd, 4096)
    except OSError:  # EIO: the other end is closed
        return b""


def test_provenance_line_holds_the_full_command(capsys, monkeypatch):
    from experiments import demo

    argv = ["--runs", "2", "--horizon-s", "3", "--onset-s", "1.5", "--seed", "3"]
    demo.main(argv)
    expected = "command: python -m experiments.demo --runs 2 --horizon-s 3 --onset-s 1.5 --seed 3"
    assert expected in capsys.readouterr().out
    # run from the shell: argv is None and the arguments come from sys.argv
    monkeypatch.setattr(sys, "argv", ["demo.py", *argv])
    demo.main(None)
    assert "command: python -m experiments.demo --runs 2 --horizon-s 3" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", ["table1.py", "--runs", "10", "--seed", "3"])
    assert provenance("experiments.table1", None) == "python -m experiments.table1 --runs 10 --seed 3"
    assert provenance("agents.train", ["--detector-kwargs", '{"threshold": 0.2}']) == \
        "python -m agents.train --detector-kwargs '{\"threshold\": 0.2}'"


@pytest.mark.parametrize("module", ["experiments.table1", "experiments.stress_test", "agents.train",
                                    "agents.evaluate", "experiments.trajectory"])
def test_overwritten_output_files_are_documented(module, monkeypatch):
    # names that leave out some arguments say so in the help of the option that places them
    help_text = " ".join(parser_of(module, monkeypatch).format_help().split())
    assert "replac" in help_text, help_text


# ------------------------------------------------------------------------------------------------ constructors
@pytest.mark.parametrize(("build", "field"), [
    (lambda: ChiSquareDetector(PLANT, threshold=-1), "threshold"),
    (lambda: ChiSquareDetector(PLANT, threshold=0.0), "threshold"),
    (lambda: CUSUMDetector(PLANT, threshold=-1), "threshold"),
    (lambda: CUSUMDetector(PLANT, drift=-1), "drift"),
    (lambda: MultipleHypothesisDetector(PLANT, threshold=1.5), "threshold"),
    (lambda: ShiryaevDelayDetector(PLANT, threshold=-0.1), "threshold"),
    (lambda: IMMDelayDetector(PLANT, threshold=0), "threshold"),
    (lambda: cruise_control(delta=-5), "delta"),
    (lambda: cruise_control(delta=0), "delta"),
    (lambda: cruise_control(delta=1.01), "delta"),
    (lambda: cruise_control(q="1"), "q"),
    (lambda: cruise_control(q=-1), "q"),
    (lambda: cruise_control(r=0), "r"),
    (lambda: LinearPlant(A="2", B=1, C=1, Q=1, R=1), "A"),
    (lambda: ProportionalController(ref="60"), "ref"),
    (lambda: ProportionalController(ref=[60, "a"]), "ref"),
    (lambda: ProportionalController(gain="1"), "gain"),
    (lambda: ProportionalController(u_max="5"), "u_max"),
    (lambda: ProportionalController(closed_loop_from=2.5), "closed_loop_from"),
    (lambda: ScriptedAttacker(StepDelay(delay=2, start=0), horizon=0), "horizon"),
    (lambda: ScriptedAttacker(StepDelay(delay=2, start=0), horizon=50, max_delay=0), "max_delay"),
    (lambda: RandomAttacker(max_delay=-1), "max_delay"),
    (lambda: RandomAttacker(seed=-1), "seed"),
])
def test_constructors_name_the_bad_field(build, field):
    with pytest.raises(ValueError, match=rf"^{field} "):
        build()


def test_the_valid_car_range_is_accepted():
    assert cruise_control(delta=1.0).A[0, 0] == 1.0  # no drag
    assert cruise_control(q=0.0).Q[0, 0] == 0.0  # no process noise
    assert cruise_control(delta=np.float64(0.5), q=np.int64(2)).Q[0, 0] == 2.0


def test_memory_infeasible_parameters_are_rejected_before_allocating(monkeypatch):
    with pytest.raises(ValueError, match=r"max_delay=1000000 needs 7\.3 TiB of memory .*transition matrix"):
        IMMDelayDetector(PLANT, max_delay=10**6)
    monkeypatch.setattr(checks, "physical_memory", lambda: 2**30)  # a 1 GiB machine
    det = IMMDelayDetector(PLANT, max_delay=100)
    with pytest.raises(ValueError, match=r"n_runs=10000000 with max_delay=100 needs .* GiB .* split the runs"):
        det.reset(10_000_000)
    det.reset(10)  # a feasible batch still works
    for cls in (MultipleHypothesisDetector, ShiryaevDelayDetector):
        with pytest.raises(ValueError, match=r"max_delay=100000000 needs .* more than this machine's 1\.0 GiB"):
            cls(PLANT, max_delay=10**8)
        with pytest.raises(ValueError, match="n_runs=100000 with max_delay=1000 needs"):
            cls(PLANT, max_delay=1000).reset(100_000)


# ------------------------------------------------------------------------------------------------ numerics
UNSTABLE = LinearPlant(A=2.0, B=1.0, C=1.0, Q=1.0, R=0.01, dt=0.1)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_a_diverging_simulation_stops_naming_run_and_step(backend):
    # x doubles every step: it overflows near step 1020, whichever path (compiled or numpy) computes it
    with pytest.raises(ValueError, match=r"run 0 \(seed 0\) diverged: its state x is inf at step 10\d\d"):
        simulate(UNSTABLE, ProportionalController(), NoAttack(), 2, 1100, seed=0, backend=backend)
    stream = simulate_stream(UNSTABLE, ProportionalController(), NoAttack(), 2, 1100, seed=0, first_run=5,
                             chunk_steps=500, backend=backend)
    assert next(stream).n_steps == next(stream).n_steps == 500  # the finite chunks come through
    with pytest.raises(ValueError, match=r"run 5 \(seed 0\) diverged: .* at step 10\d\d"):
        next(stream)
    # a stable plant is untouched
    assert np.isfinite(simulate(PLANT, ProportionalController(), NoAttack(), 2, 1100, seed=0, backend=backend).x).all()


@pytest.fixture(scope="module")
def data():
    traj = simulate(PLANT, ProportionalController(), StepDelay(delay=2, start=50), 3, 80, seed=0)
    return traj.u[..., 0], traj.y[..., 0]


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_imm_overflow_on_finite_input_is_an_error_in_batch_and_streaming(data, backend):
    u, y = data
    det = IMMDelayDetector(PLANT, backend=backend)
    message = r"IMMDelayDetector statistic is nan at run 0, time 12 although the input is finite: .*rescale"
    with pytest.raises(ValueError, match=message):
        det.run(u, y * 1e155)
    for n_runs in (1, 3):  # the one-run fast path and the general one
        det.reset(n_runs)
        with pytest.raises(ValueError, match=message):
            det.update(None, y[:n_runs, 0] * 1e155)
            for t in range(1, y.shape[1]):
                det.update(u[:n_runs, t - 1], y[:n_runs, t] * 1e155)
    assert np.isfinite(det.run(u, y * 1e100).statistic).all()  # large but harmless is not refused


@pytest.mark.parametrize("cls", BASELINES)
def test_baseline_overflow_on_finite_input_is_an_error(data, cls):
    u, y = data
    with pytest.raises(ValueError, match=rf"{cls.__name__} statistic is (nan|inf) at run 0, time \d+ although"):
        cls(PLANT).run(u, y * 1e155)


@pytest.mark.parametrize("make", [lambda: IMMDelayDetector(PLANT), lambda: IMMDelayDetector(PLANT, backend="numpy"),
                                  *[lambda cls=cls: cls(PLANT) for cls in BASELINES]])
def test_an_empty_horizon_gives_an_empty_result(make):
    result = make().run(np.zeros((4, 0)), np.zeros((4, 0)))
    assert result.statistic.shape == result.alarm.shape == (4, 0)
    with pytest.raises(ValueError, match="n_runs must be >= 1"):
        make().run(np.zeros((0, 5)), np.zeros((0, 5)))


def test_checks_helpers():
    assert checks.non_finite_at(np.array([[1.0, 2.0], [np.inf, np.nan]])) == (1, 0)
    assert checks.non_finite_at(np.full((2, 2), 1e308)) is None  # the sum overflows, the entries do not
    assert checks.format_bytes(8 * 10**12) == "7.3 TiB"
    with pytest.raises(ValueError, match="x must be a real number or an array of real numbers"):
        checks.numeric_array("x", [True, False])


def test_main_functions_accept_prog():
    # the console script passes its own name for usage lines
    for module in COMMANDS:
        assert "prog" in inspect.signature(importlib.import_module(module).main).parameters, module
