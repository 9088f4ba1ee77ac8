"""Publish a finished board into the documentation site: ``docs/leaderboard.md`` (the board's Markdown report,
its figures linked), ``docs/figures/board/*.png`` and ``docs/data/leaderboard.json`` (its rows and meta).

    python -m experiments.board.publish [results/leaderboard] [--docs docs] [--stress-test [PATH]]

Run it on the default board (``make leaderboard``) to refresh the committed page; nothing is recomputed.
``--stress-test`` first attaches the adaptive-stealth column anew, from the first usable stress-test JSON
among PATH (default: ``results/stress_test/stress_test.json``, then ``docs/data/stress_test.json``), and
rewrites the board folder's reports with it: a finished stress test reaches the published board without
rerunning the board.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from delay_env.arguments import command_parser
from delay_env.results import strict_json, write_atomic
from experiments.board.report import markdown_page
from experiments.stress.report import STRESS_RESULTS

FIGURES = Path("figures") / "board"


ADAPTIVE_FIELDS = ("adaptive_stealth_s2", "adaptive_stealth_se_s2", "adaptive_attacker")


def reattach_stress(board_dir: Path, stress_paths) -> list[str]:
    """Replace the adaptive-stealth fields of the board in ``board_dir`` by those of the first usable stress
    test among ``stress_paths`` and rewrite its reports (figures included); returns the notes on what was used."""
    from experiments.board.report import attach_adaptive, write_reports
    from experiments.stress.report import adaptive_stealth

    board = json.loads((board_dir / "leaderboard.json").read_text())
    rows, meta = board["rows"], board["meta"]
    for r in rows:
        r.update(dict.fromkeys(ADAPTIVE_FIELDS))
    found, notes = adaptive_stealth(stress_paths, {f: meta["fa_budget"] for f in meta["families"]})
    attach_adaptive(rows, found)
    meta["stress_test"] = notes
    write_reports(rows, board_dir, meta)
    return notes


def publish(board_dir: Path, docs: Path) -> list[Path]:
    """Copy the board of ``board_dir`` into ``docs``; returns the files written."""
    source = board_dir / "leaderboard.json"
    if not source.is_file():
        raise FileNotFoundError(f"{source} not found: run the board first (python -m experiments.leaderboard)")
    board = json.loads(source.read_text())
    pictures = sorted(board_dir.glob("add_*.png"))
    (docs / FIGURES).mkdir(parents=True, exist_ok=True)
    (docs / "data").mkdir(parents=True, exist_ok=True)
    written = []
    for picture in pictures:
        written.append(Path(shutil.copyfile(picture, docs / FIGURES / picture.name)))
    page = markdown_page(board["rows"], board["meta"], [p.name for p in pictures], figure_dir=f"{FIGURES.as_posix()}/")
    written.append(write_atomic(docs / "leaderboard.md", page))
    written.append(write_atomic(docs / "data" / "leaderboard.json", strict_json(board, indent=None)))
    return written


def main(argv: list[str] | None = None, *, prog: str | None = None) -> None:
    """Run the command with ``argv`` (default ``sys.argv[1:]``); ``prog`` names it in usage lines."""
    parser = command_parser(__doc__, prog=prog or "python -m experiments.board.publish")
    parser.add_argument("board", type=Path, nargs="?", default=Path("results/leaderboard"),
                        help="the board's --out folder (default results/leaderboard)")
    parser.add_argument("--docs", type=Path, default=Path("docs"), help="the documentation folder (default docs)")
    parser.add_argument("--stress-test", type=Path, nargs="?", const=STRESS_RESULTS, default=None,
                        help="attach the adaptive-stealth column from this stress-test JSON first (no PATH: "
                             "results/stress_test/stress_test.json, then docs/data/stress_test.json)")
    args = parser.parse_args(argv)
    if not (args.board / "leaderboard.json").is_file():
        parser.error(f"board: {args.board / 'leaderboard.json'} is not a file (run the board first)")
    if args.stress_test is not None:
        paths = args.stress_test if isinstance(args.stress_test, tuple) else (args.stress_test,)
        for note in reattach_stress(args.board, paths):
            print(note)
    for path in publish(args.board, args.docs):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
