"""Retrain one learned attacker of a committed stress test and compare its training curve with the file's.

    python -m experiments.stress.retrain cusum delay ppo 0 [--repeats 3] [--json docs/data/stress_test.json]

Trains the row's attacker (:func:`experiments.stress.learned.train_attacker`) with the file's settings (its
detector's calibrated threshold, the budget, the attack cap, the seed) ``--repeats`` times in this process and
prints, for each, whether its training curve equals the committed one bit for bit and, if not, the first
rollout where they part. How a moved row is told apart from a nondeterministic one: same code and packages,
same curve (``docs/stress_test.md``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from delay_env.arguments import command_parser, positive_int
from experiments.stress.learned import LEARNED, train_attacker
from experiments.stress.setting import OBJECTIVES, Setting


def committed_row(report: dict, detector: str, objective: str, attacker: str, seed: int) -> dict:
    """The row of ``attacker`` (seed ``seed``) against ``detector`` on ``objective`` in a stress-test JSON."""
    for row in report["rows"]:
        if (row["detector"], row["objective"], row["kind"], row["seed"]) == (detector, objective, attacker, seed):
            return row
    raise ValueError(f"no {attacker} row with seed {seed} against {detector!r} on {objective!r} in the report")


def first_difference(curve: list[dict], committed: list[dict]) -> int | None:
    """Index of the first rollout where two training curves differ (None: equal, lengths included)."""
    for index, (mine, theirs) in enumerate(zip(curve, committed, strict=False)):
        if mine != theirs:
            return index
    return None if len(curve) == len(committed) else min(len(curve), len(committed))


def retrain(report: dict, row: dict) -> list[dict]:
    """The training curve of ``row``'s attacker retrained with the report's settings."""
    meta = report["meta"]
    calibration = meta["calibration"][row["detector"]][row["objective"]]
    budget = meta["recurrent_timesteps" if row["kind"] == "recurrent-ppo" else "timesteps"]
    setting = Setting(family=row["family"], objective=row["objective"], max_attack_delay=row["max_attack_delay"],
                      horizon=meta["horizon"])
    _, curve, _ = train_attacker(row["kind"], setting, row["detector"], calibration["threshold"],
                                 calibration["alarm_on_low"], timesteps=budget, seed=row["seed"])
    return curve


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    parser = command_parser(__doc__, prog=prog or "python -m experiments.stress.retrain")
    parser.add_argument("detector", help="the row's detector (as in the JSON)")
    parser.add_argument("objective", choices=OBJECTIVES)
    parser.add_argument("attacker", choices=LEARNED)
    parser.add_argument("seed", type=int)
    parser.add_argument("--repeats", type=positive_int, default=1, help="trainings in this process")
    parser.add_argument("--json", type=Path, default=Path("docs/data/stress_test.json"), help="stress-test report")
    args = parser.parse_args(argv)
    try:
        report = json.loads(args.json.read_text())
        row = committed_row(report, args.detector, args.objective, args.attacker, args.seed)
    except (OSError, ValueError, KeyError) as err:
        parser.error(f"argument --json: {args.json}: {err!r}")
    for repeat in range(args.repeats):
        start = time.perf_counter()
        curve = retrain(report, row)
        where = first_difference(curve, row["training_curve"])
        verdict = "equal to the committed curve" if where is None else f"parts from it at rollout {where}"
        print(f"training {repeat + 1}: {time.perf_counter() - start:.0f} s, {len(curve)} rollouts, {verdict}",
              flush=True)


if __name__ == "__main__":
    main()
