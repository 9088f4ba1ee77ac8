"""The README's promises: its two commands exist as make targets, and its code blocks run."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_commands_are_make_targets():
    readme = (ROOT / "README.md").read_text()
    assert len(readme) < 50_000  # a readable page, not a corrupted one
    targets = set(re.findall(r"^([a-z]+):", (ROOT / "Makefile").read_text(), re.M))
    for command in ("make leaderboard", "make test"):
        assert command in readme
        assert command.split()[1] in targets
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_readme_python_blocks_run():
    readme = (ROOT / "README.md").read_text()
    namespace: dict = {}
    for block in re.findall(r"```python\n(.*?)```", readme, re.S):
        code = "\n".join(line for line in block.splitlines() if "mypackage" not in line)
        exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own examples
    assert namespace["res"].statistic.shape == (100, 3500)
