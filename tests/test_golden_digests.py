"""Declared versions are honest: every built-in detector's and the physics core's numbers on fixed seeds match
the digest recorded under the same versions (``tests/golden.py``), so cached and committed results keyed by
those versions are never served for other numbers."""

import numpy as np
import pytest

from delay_env.plant import FAMILIES
from delay_env.versions import package_versions
from detectors.registry import BUILTIN
from experiments.board.suite import FAMILIES as SUITE_FAMILIES
from experiments.board.suite import FAMILY_VERSIONS
from tests import golden

CASES = golden.cases()
RECORDED = golden.load()


@pytest.mark.parametrize("name", list(CASES))
def test_numbers_match_the_digest_recorded_under_the_same_versions(name):
    case, recorded = CASES[name], RECORDED["cases"].get(name)
    assert recorded is not None, f"no golden digest for {name}: record it with `python -m tests.golden {name}`"
    now = case.record()
    assert now["versions"] == recorded["versions"], (
        f"{name}: versions {recorded['versions']} -> {now['versions']}; record the new digest with "
        f"`python -m tests.golden {name}`")
    packages = "" if RECORDED["packages"] == package_versions() else (
        f" (recorded with {RECORDED['packages']}, installed {package_versions()}: if only the packages differ, "
        "that is where the numbers moved)")
    assert now["digest"] == recorded["digest"], (
        f"{name}: numbers changed without a version bump: bump {case.bump}, then `python -m tests.golden "
        f"{name}`{packages}")


def test_every_builtin_every_plant_and_family_has_a_case():
    assert {f"detector:{name}" for name in BUILTIN} <= set(CASES)
    assert {f"family:{f}" for f in SUITE_FAMILIES} | {f"environments:{f}" for f in FAMILIES} <= set(CASES)
    assert set(FAMILY_VERSIONS) == set(SUITE_FAMILIES)
    for name, cls in BUILTIN.items():  # declared in the class itself, not inherited from another built-in
        assert "version" in vars(cls) and isinstance(cls.version, int) and cls.version >= 1, name


def test_a_changed_number_fails_and_names_the_version_to_bump(monkeypatch):
    """Not vacuous: the CUSUM's numbers moved by a relative 1e-6 (above the digest's rounding) fail its case."""
    from detectors.baselines import CUSUMDetector

    case = CASES["detector:cusum"]
    before = case.record()
    original = CUSUMDetector.update

    def nudged(self, u_prev, y_t):
        statistic, alarm = original(self, u_prev, y_t)
        return statistic * (1 + 1e-6), alarm

    monkeypatch.setattr(CUSUMDetector, "update", nudged)
    after = case.record()
    assert after["versions"] == before["versions"] and after["digest"] != before["digest"]
    assert "CUSUMDetector.version in detectors/baselines.py" == case.bump


def test_rounding_noise_keeps_the_digest():
    x = np.linspace(0.1, 1e4, 1000)
    assert golden.digest(x) == golden.digest(x * (1 + 1e-13))
    assert golden.digest(x) != golden.digest(x * (1 + 1e-7))
