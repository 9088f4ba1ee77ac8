"""The README's promises: its two commands exist as make targets, and its code blocks run."""

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_command(fragment: str) -> list[str]:
    """The README's quickstart command line that contains ``fragment``, split as the shell would (its comment
    dropped), with ``python`` the test's interpreter."""
    line = next(line for block in re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
                for line in block.splitlines() if fragment in line)
    words = shlex.split(line, comments=True)
    assert words[0] == "python", line
    return [sys.executable, *words[1:]]


def test_readme_commands_are_make_targets():
    readme = (ROOT / "README.md").read_text()
    assert len(readme) < 50_000  # a readable page, not a corrupted one
    targets = set(re.findall(r"^([a-z]+):", (ROOT / "Makefile").read_text(), re.M))
    for command in ("make leaderboard", "make test"):
        assert command in readme
        assert command.split()[1] in targets
    assert "make test-all" in (ROOT / ".ci" / "run").read_text()  # CI runs the slow tier too


def test_readme_is_short():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150  # the details live in docs/guide.md


@pytest.mark.parametrize("page", ["README.md", "docs/guide.md"])
def test_python_blocks_run(page):
    """Each block of the README and the user guide runs on its own (a fresh namespace), as a reader copies
    one."""
    text = (ROOT / page).read_text()
    ran = {}
    for block in re.findall(r"```python\n(.*?)```", text, re.S):
        if block.startswith("# my_detector.py"):  # a plug-in's file, run by the board test below
            continue
        code = "\n".join(line for line in block.splitlines() if "mypackage" not in line)
        namespace: dict = {}
        exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own examples
        ran.update(namespace)
    assert ran["sb3_venv"].num_envs == 8 and ran["sb3_venv"].reset().shape == (8, 5)
    if page == "README.md":
        assert ran["model"].num_timesteps >= 512 and ran["env"].spec.kwargs["family"] == "realistic"
    else:
        assert ran["res"].statistic.shape == (100, 3500) and ran["det"].threshold == 20.0


@pytest.mark.slow
def test_readme_put_your_detector_on_the_board_runs_as_written(tmp_path):
    readme = (ROOT / "README.md").read_text()
    plugin = next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if b.startswith("# my_detector.py"))
    command = next(b for b in re.findall(r"```bash\n(.*?)```", readme, re.S) if "my_detector:MyDetector" in b)
    (tmp_path / "my_detector.py").write_text(plugin)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": str(ROOT)}
    done = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    board = json.loads((tmp_path / "results" / "my_board" / "leaderboard.json").read_text())
    mine = [r for r in board["rows"] if r["detector"] == "my_detector:MyDetector"]
    assert mine and all(r["status"] == "ok" for r in mine) and "FAILED" not in done.stdout


@pytest.mark.slow
def test_readme_table1_quickstart_runs_as_written(tmp_path):
    done = subprocess.run(readme_command("experiments.table1"), cwd=tmp_path, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr[-3000:]
    rows = (tmp_path / "results" / "table1_literal.csv").read_text().splitlines()
    assert len(rows) == 13 and "5000" in done.stdout
