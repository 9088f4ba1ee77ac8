"""Publish a finished board into the documentation site: ``docs/leaderboard.md`` (the board's Markdown report,
its figures linked), ``docs/figures/board/*.png`` and ``docs/data/leaderboard.json`` (its rows and meta).

    python -m experiments.board.publish [results/leaderboard] [--docs docs]

Run it on the default board (``make leaderboard``) to refresh the committed page; nothing is recomputed.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from delay_env.arguments import command_parser
from delay_env.results import strict_json, write_atomic
from experiments.board.report import markdown_page

FIGURES = Path("figures") / "board"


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
    args = parser.parse_args(argv)
    if not (args.board / "leaderboard.json").is_file():
        parser.error(f"board: {args.board / 'leaderboard.json'} is not a file (run the board first)")
    for path in publish(args.board, args.docs):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
