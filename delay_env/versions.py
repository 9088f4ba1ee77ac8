"""What cached and committed results are keyed by: declared versions, model files' content and the installed
numerical packages, never the bytes of source files (a comment or docstring edit stales nothing).

Every piece of code that computes numbers declares a version next to it and bumps it when its numbers change:
:data:`delay_env.core.PHYSICS_VERSION` (simulator and environments), ``version`` on every built-in detector
class (:class:`detectors.Detector`), :data:`experiments.board.suite.FAMILY_VERSIONS` and ``SUITE_VERSION``
(the scenarios), ``BOARD_VERSION``, ``BOUND_VERSION``, ``STRESS_VERSION``, ``READINGS_VERSION`` (the
experiments that write cached or committed data). ``tests/test_golden_digests.py`` pins a digest of the numbers
of each detector and physics family on fixed seeds; a change of numbers without a bump fails it, naming the
version to bump.
"""

from __future__ import annotations

import functools
import hashlib
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

#: The installed packages whose versions move numbers (part of every cache key; pinned for reproduction in
#: ``constraints.txt``).
NUMERICAL_PACKAGES = ("numpy", "scipy", "numba", "torch", "stable-baselines3", "sb3-contrib", "gymnasium")


@functools.cache
def package_versions() -> dict[str, str]:
    """``{package: installed version}`` of :data:`NUMERICAL_PACKAGES` ("not installed" for a missing one)."""
    found = {}
    for name in NUMERICAL_PACKAGES:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = "not installed"
    return found


def file_digest(*paths: str | Path) -> str:
    """SHA-256 of one file's bytes; of several paths or a folder, over the name and bytes of each file (a
    folder's files sorted; a missing file enters as ``missing``)."""
    if len(paths) == 1 and Path(paths[0]).is_file():
        return hashlib.sha256(Path(paths[0]).read_bytes()).hexdigest()
    digest = hashlib.sha256()
    for path in map(Path, paths):
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
        for file in files:
            digest.update(file.name.encode())
            digest.update(file.read_bytes() if file.is_file() else b"missing")
    return digest.hexdigest()
