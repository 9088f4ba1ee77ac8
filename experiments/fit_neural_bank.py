"""Fit the offset of the neural-bank detector (detectors.neural_bank): the GRU's log odds onto the bank's scale.

    python -m experiments.fit_neural_bank [--neural-model PATH ...] [--runs 2000] [--fa-budget 0.01]
    python -m experiments.fit_neural_bank --population population   # the population fits' pair

For each GRU model (default: the shipped one and its replay-held-out twin) with the shipped learned bank:
simulate ``--runs`` clean runs of the realistic family's calibration scenario, re-seeded with a training
seed (disjoint from every board and stress-test seed, asserted; with ``--population population``: the
population's calibration scenario on a seed of its ``train`` population, and by default the GRU and the bank
fitted on it, :mod:`detectors.population_bank`), take each run's peak statistic of the bank
(its CUSUM) and of the GRU (its log odds), and set ``offset = q_bank - q_gru``, the difference of their
``1 - fa_budget`` quantiles: at a common threshold each part alone would raise about as many false alarms.
Writes the table of offsets (keyed by both model files' SHA-256 and the statistics' code) to
``detectors/models/neural_bank.npz`` (with ``--population``: ``neural_bank_population.npz``), replacing the
entries of the pairs it fits, keeping the others fitted on the same code and dropping the rest.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agents.train_detector import training_seeds
from delay_env.arguments import (
    command_parser,
    non_negative_int,
    open_unit_float,
    positive_int,
    provenance,
    run_command,
)
from delay_env.population import train_seeds
from delay_env.results import write_atomic
from delay_env.versions import package_versions
from detectors.learned_bank import SHIPPED_MODEL as SHIPPED_BANK
from detectors.learned_bank import LearnedBankDetector
from detectors.neural import SHIPPED_MODEL as SHIPPED_GRU
from detectors.neural import NeuralDelayDetector
from detectors.neural_bank import (
    SHIPPED_OFFSETS,
    load_offsets,
    log_odds,
    offset_key,
    statistics_version,
)
from detectors.population_bank import SHIPPED_GRU as POPULATION_GRU
from detectors.population_bank import SHIPPED_MODEL as POPULATION_BANK
from detectors.population_bank import SHIPPED_OFFSETS as POPULATION_OFFSETS
from experiments.learned_detectors import HOLDOUT_MODEL
from experiments.seeds import check_disjoint
from experiments.select_detector import simulate_scenario

#: The training group whose seed simulates the clean runs (the GRU's data use groups 0 ... 20, the bank's 0 ... 81).
OFFSET_GROUP = 999


def clean_scenario(seed: int = 0, population: str | None = None):
    """The calibration scenario (no attack) of the realistic family, or of ``population``, re-seeded from
    training seed ``seed`` (of the population's ``train`` seeds)."""
    from experiments.board.suite import CALIBRATION, family_suite

    seeds = train_seeds if population else training_seeds
    data_seed = seeds(seed, OFFSET_GROUP + 1)[OFFSET_GROUP]
    check_disjoint([data_seed])
    scenario = next(s for s in family_suite(population or "realistic") if s.name == CALIBRATION)
    return dataclasses.replace(scenario, seed=data_seed)


def bank_peaks(bank_model: str | Path, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Each clean run's peak statistic of the bank (runs ``u``, ``y`` shaped (n_runs, T))."""
    return LearnedBankDetector(model=bank_model).run(u, y).statistic.max(axis=1)


def fit_offset(neural_model: str | Path, bank_model: str | Path, u: np.ndarray, y: np.ndarray,
               fa_budget: float, bank_peak: np.ndarray | None = None) -> dict:
    """The offset of a (GRU, bank) pair from clean runs ``u``, ``y`` (n_runs, T), with the quantiles behind it
    (``bank_peak``: the bank's :func:`bank_peaks` of these runs, if already known)."""
    bank_peak = bank_peaks(bank_model, u, y) if bank_peak is None else bank_peak
    gru_peak = log_odds(NeuralDelayDetector(model=neural_model).run(u, y).statistic).max(axis=1)
    q_bank, q_gru = (float(np.quantile(peak, 1.0 - fa_budget)) for peak in (bank_peak, gru_peak))
    return {"offset": q_bank - q_gru, "bank_quantile": q_bank, "gru_log_odds_quantile": q_gru}


def save_offsets(table: dict, path: Path) -> Path:
    """Write the offsets file atomically (an interrupted run leaves the previous file whole)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, config=json.dumps(table))
    return write_atomic(path, buffer.getvalue())


def main(argv: Sequence[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m experiments.fit_neural_bank")
    parser.add_argument("--neural-model", type=Path, action="append", default=None,
                        help=f"GRU model file (repeatable; default the shipped {SHIPPED_GRU.name} and "
                             f"{HOLDOUT_MODEL.name}; with --population {POPULATION_GRU.name})")
    parser.add_argument("--bank-model", type=Path, default=None,
                        help=f"learned-bank model file (default {SHIPPED_BANK.name}; with --population "
                             f"{POPULATION_BANK.name})")
    parser.add_argument("--population", choices=("population",), default=None,
                        help="fit on the clean runs of this population's train seeds")
    parser.add_argument("--runs", type=positive_int, default=2000, help="clean runs")
    parser.add_argument("--fa-budget", type=open_unit_float, default=0.01, help="false-alarm rate matched")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="training seed of the clean runs")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"offsets file (.npz; default {SHIPPED_OFFSETS.name}, with --population "
                             f"{POPULATION_OFFSETS.name})")
    args = parser.parse_args(argv)
    models = args.neural_model or ([POPULATION_GRU] if args.population else [SHIPPED_GRU, HOLDOUT_MODEL])
    args.bank_model = args.bank_model or (POPULATION_BANK if args.population else SHIPPED_BANK)
    args.out = args.out or (POPULATION_OFFSETS if args.population else SHIPPED_OFFSETS)
    for path in (*models, args.bank_model):
        if not path.is_file():
            parser.error(f"no model file {path}")
    start = time.perf_counter()
    scenario = clean_scenario(args.seed, args.population)
    traj = simulate_scenario(scenario, args.runs)
    u, y = traj.u[..., 0], traj.y[..., 0]
    table = load_offsets(args.out)
    code = statistics_version()  # entries fitted on other versions of the statistics are stale: dropped
    table["offsets"] = {key: entry for key, entry in table["offsets"].items() if key.endswith(f"+{code}")}
    bank_peak = bank_peaks(args.bank_model, u, y)  # the same for every GRU
    simulated = time.perf_counter() - start
    for model in models:
        began = time.perf_counter()
        fitted = fit_offset(model, args.bank_model, u, y, args.fa_budget, bank_peak)
        table["offsets"][offset_key(model, args.bank_model)] = {
            **fitted, "training_seconds": simulated + time.perf_counter() - began, "neural_model": model.name,
            "bank_model": args.bank_model.name, "runs": args.runs,
            "steps": int(y.shape[1]), "fa_budget": args.fa_budget, "data_seed": scenario.seed,
            "scenario": scenario.name, "family": scenario.family, "packages": package_versions(),
            "command": provenance("experiments.fit_neural_bank", argv)}
        print(f"{model.name} + {args.bank_model.name}: offset {fitted['offset']:.4f} (bank quantile "
              f"{fitted['bank_quantile']:.4f}, GRU log-odds quantile {fitted['gru_log_odds_quantile']:.4f})")
    path = save_offsets(table, args.out)
    seconds = time.perf_counter() - start
    print(f"wrote {path}: {(1 + len(models)) * u.size / seconds:,.0f} run-steps/s, {seconds:.0f} s "
          f"(`{provenance('experiments.fit_neural_bank', argv)}`)")


if __name__ == "__main__":
    run_command(main, note="the offsets file is unchanged; rerun the command")
