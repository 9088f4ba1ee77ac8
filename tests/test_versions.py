"""Results are keyed by declared versions, not by source bytes: a comment or docstring edit in ``detectors/`` or
``delay_env/`` keeps every cache key and the committed stress results fresh; a version bump, a plug-in edit or
another package version changes exactly the keys that depend on it."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from delay_env.versions import NUMERICAL_PACKAGES, file_digest, package_versions
from experiments.board.work import detector_identity
from experiments.stress.report import identity_changes

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = "tests.misbehaving_detectors:RaisesInUpdate"

#: Prints the board keys of every built-in and a plug-in, their stress identities and the committed stress
#: results' notes, as JSON (run in a copy of the repository).
KEYS = f"""
import json
import detectors
from detectors.registry import BUILTIN
from experiments.board.suite import family_suite
from experiments.board.cache import digest
from experiments.board.work import Task, detector_identity
from experiments.stress.report import STRESS_RESULTS, usable_stress_results
from experiments.stress.tasks import stress_identity
specs = [*BUILTIN, {PLUGIN!r}]
scenarios = [s for family in ("paper", "realistic") for s in family_suite(family) if s.name == "table1"]
board = {{f"{{d}} {{s.family}}": digest(Task(d, "{{}}", s, 0, 100, (1.0,), digest(detector_identity(d))).key())
          for d in specs for s in scenarios}}
stress = {{d: digest(stress_identity(d)) for d in specs}}
meta = json.loads(STRESS_RESULTS[1].read_text())["meta"]  # the committed run's family and budget
usable, notes = usable_stress_results(STRESS_RESULTS[1:], {{meta["family"]: meta["fa_budget"]}})
fresh = sorted({{s["detector"] for s in usable[1]["summary"]}}) if usable else []
print(json.dumps({{"where": detectors.__file__, "board": board, "stress": stress, "notes": notes, "fresh": fresh}}))
"""


def _copy(tmp: Path) -> Path:
    for name in ("delay_env", "detectors", "experiments", "agents", "tests"):
        shutil.copytree(ROOT / name, tmp / name, ignore=shutil.ignore_patterns("__pycache__"))
    (tmp / "docs" / "data").mkdir(parents=True)
    shutil.copy(ROOT / "docs" / "data" / "stress_test.json", tmp / "docs" / "data")
    return tmp


def _keys(tree: Path) -> dict:
    done = subprocess.run([sys.executable, "-c", KEYS], cwd=tree, env={"PYTHONPATH": str(tree), "PATH": ""},
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    keys = json.loads(done.stdout.strip().splitlines()[-1])
    assert Path(keys.pop("where")).is_relative_to(tree)  # the copy's code ran, not the installed one
    return keys


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new, 1))


@pytest.mark.slow
def test_docstring_edits_keep_every_key_and_the_committed_stress_results_fresh(tmp_path):
    original = _keys(_copy(tmp_path / "original"))
    assert original["fresh"], original["notes"]  # the committed stress results are fresh as committed
    assert not [n for n in original["notes"] if "stale" in n], original["notes"]

    edited = _copy(tmp_path / "edited")
    _edit(edited / "detectors" / "baselines.py", '"""', '"""Edited. ')  # the module docstring
    _edit(edited / "detectors" / "baselines.py", "class CUSUMDetector(_PlantDetector):\n    \"\"\"",
          "class CUSUMDetector(_PlantDetector):\n    \"\"\"An edited docstring. ")
    _edit(edited / "detectors" / "imm.py", "\nimport ", "\n# a new comment\nimport ")
    _edit(edited / "delay_env" / "core.py", "NOISE_BLOCK = 1024\n", "NOISE_BLOCK = 1024  # steps per noise block\n")
    _edit(edited / "tests" / "misbehaving_detectors.py", "\nimport ", "\n# a new comment\nimport ")
    after = _keys(edited)
    assert after["stress"] == {**original["stress"], PLUGIN: after["stress"][PLUGIN]}
    assert after["stress"][PLUGIN] != original["stress"][PLUGIN]  # a plug-in is keyed by its file's bytes
    plugin = {k for k in original["board"] if k.startswith(PLUGIN)}
    assert {k for k in original["board"] if original["board"][k] != after["board"][k]} == plugin
    assert (after["fresh"], after["notes"]) == (original["fresh"], original["notes"])

    bumped = _copy(tmp_path / "bumped")
    source = bumped / "detectors" / "baselines.py"
    text = source.read_text()
    at = text.index("    version = 1\n", text.index("class CUSUMDetector("))
    source.write_text(text[:at] + "    version = 2\n" + text[at + len("    version = 1\n"):])
    changed = _keys(bumped)
    moved = {d for d in changed["stress"] if changed["stress"][d] != original["stress"][d]}
    assert moved == {"cusum", PLUGIN}  # the bumped detector, and a plug-in (which may build on any built-in)
    assert "cusum" not in changed["fresh"] and any("cusum stale (detector.version 1 -> 2)" in n
                                                  for n in changed["notes"])


def test_identity_changes_names_what_moved():
    recorded = {"detector": {"version": 1}, "packages": {"numpy": "2.3.1"}, "physics": 1}
    assert identity_changes(recorded, recorded) == ""
    assert identity_changes(recorded, {**recorded, "packages": {"numpy": "2.4.6"}}) == (
        "packages.numpy '2.3.1' -> '2.4.6'")
    assert identity_changes(None, recorded) == "no versions recorded"


def test_keys_carry_the_numerical_packages_and_model_contents(tmp_path):
    assert set(package_versions()) == set(NUMERICAL_PACKAGES)
    from experiments.board.work import numbers_identity

    assert numbers_identity()["packages"] == package_versions()
    bank = detector_identity("learned-bank")
    assert bank["models"] == {"learned_bank.npz": file_digest(ROOT / "detectors/models/learned_bank.npz")}
    model = tmp_path / "model.npz"
    shutil.copy(ROOT / "detectors/models/neural_gru.npz", model)
    trained = detector_identity(f"neural:{model}")
    assert trained["version"] == detector_identity("neural")["version"] and trained["model"]


def test_every_shipped_model_is_declared_by_a_builtin():
    """A model file a built-in reads but does not declare would change its numbers under the same key."""
    from detectors.registry import BUILTIN

    declared = {Path(m).resolve() for cls in BUILTIN.values() for m in cls.shipped_models}
    shipped = {p.resolve() for p in (ROOT / "detectors" / "models").iterdir() if not p.name.startswith(".")}
    assert shipped == declared
