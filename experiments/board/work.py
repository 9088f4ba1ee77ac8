"""Units of leaderboard work, reduced to plain JSON-able data (cached, sent between processes).

- :func:`probe`: build a detector once, report its default threshold, alarm side and a hash of its source;
- :func:`run_task`: a detector on a chunk of runs of a scenario, reduced to per-run numbers.

Neither raises for a detector's fault: a detector that cannot be imported or built, raises, or breaks the
protocol (:mod:`detectors.protocol`) yields ``status = "failed"`` with the error.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import inspect
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import detectors
from delay_env import PLANTS
from detectors.protocol import check_statistics
from detectors.registry import BUILTIN, load_detector, model_file
from detectors.sb3 import CONFIG_NAME
from experiments.board.suite import SUITE_VERSION, Scenario

#: Bump when the layout of a cached result changes.
RESULT_FORMAT = 3
ROOT = Path(detectors.__file__).resolve().parents[1]
REGISTRY = ROOT / "detectors" / "registry.py"


@functools.cache
def code_hash(detector: str | None = None) -> str:
    """SHA-256 over the source files that decide the board's numbers: the simulation (``delay_env/``), the
    board's reduction (``experiments/board/``) and the detectors (all of ``detectors/``, or with a
    ``detector`` spec the files behind it, :func:`detector_files`, so that an edit to one detector
    invalidates the cached numbers of that detector alone)."""
    files = [*package_files("delay_env"), *detector_files(detector), *package_files("experiments/board")]
    return files_hash(files, detector)


def files_hash(paths, spec: str | None = None) -> str:
    """SHA-256 over the paths (relative to the repository) and bytes of ``paths``, in order; with a built-in
    ``spec``, ``detectors/registry.py`` enters as :func:`registry_source` of it."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(str(path.relative_to(ROOT)).encode())
        digest.update(registry_source(spec) if path == REGISTRY and spec in BUILTIN else path.read_bytes())
    return digest.hexdigest()


def registry_source(spec: str) -> bytes:
    """``detectors/registry.py`` as far as it decides a built-in's numbers: its source without its top-level
    imports of ``detectors`` modules, its ``BUILTIN`` table and blank lines; the class ``spec`` names is written
    out in the table's place (``module:qualname``), so that adding or editing another built-in keeps this one's
    cache."""
    source = REGISTRY.read_text()
    cut: set[int] = set()
    for node in ast.parse(source).body:
        table = isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "BUILTIN" for t in node.targets)
        if table or _imported_modules(node):
            cut.update(range(node.lineno - 1, node.end_lineno or node.lineno))
    kept = "".join(line for i, line in enumerate(source.splitlines(keepends=True)) if i not in cut and line.strip())
    cls = BUILTIN[spec]
    return f"{kept}BUILTIN[{spec!r}] = {cls.__module__}:{cls.__qualname__}\n".encode()


def package_files(package: str) -> list[Path]:
    """:func:`source_files` of a folder of the repository."""
    return source_files(ROOT / package)


def detector_files(spec: str | None) -> list[Path]:
    """The files of ``detectors/`` that decide a built-in detector's numbers: the module of its class and
    every ``detectors`` module it imports (transitively, lazy imports included), the package's
    ``__init__.py`` and ``registry.py`` (hashed as :func:`registry_source`), and the shipped models (files or
    folders of ``detectors/models``) those modules name in a string. Every source file of ``detectors/`` for
    any other spec (or None)."""
    if spec not in BUILTIN:
        return package_files("detectors")
    package = ROOT / "detectors"
    modules: set[Path] = set()
    names: set[str] = set()
    todo = [Path(inspect.getfile(BUILTIN[spec])).resolve()]
    while todo:
        path = todo.pop()
        if path in modules:
            continue
        modules.add(path)
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                names.add(node.value)
            for name in _imported_modules(node):
                found = package.joinpath(*name.split(".")[1:])
                todo += [p for p in (found.with_suffix(".py"), found / "__init__.py") if p.is_file()]
    models = sorted(p for p in (package / "models").glob("*") if p.name in names)
    shipped = [f for m in models for f in ([m] if m.is_file() else sorted(q for q in m.rglob("*") if q.is_file()))]
    return sorted(modules | {package / "__init__.py", package / "registry.py"}) + shipped


def _imported_modules(node: ast.AST) -> list[str]:
    """Submodules of ``detectors`` an import statement names (``from detectors import x`` names x; the
    package's ``__init__`` is not followed: it imports every detector)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
        names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
    else:
        return []
    return [n for n in names if n.startswith("detectors.")]


def source_files(folder: Path) -> list[Path]:
    """The files under ``folder`` that decide numbers: Python source and shipped models (``.npz``, ``.zip``)."""
    return sorted(p for p in folder.rglob("*") if p.suffix in (".py", ".npz", ".zip") and p.is_file())


def detector_source_hash(spec: str) -> str:
    """Hash of the code behind a detector spec: built-ins are covered by :func:`code_hash`; a trained model
    ``neural:PATH`` / ``sb3:PATH`` by its file; a plugin ``package.module:Class`` by the bytes of its module
    file (found without importing the module itself)."""
    if spec in BUILTIN:
        return "builtin"
    model = model_file(spec)
    if model is not None:  # a trained model: its file and the config beside it
        digest = hashlib.sha256()
        for path in (Path(model), Path(model).with_name(CONFIG_NAME)):
            digest.update(path.read_bytes() if path.is_file() else b"missing")
        return digest.hexdigest()
    module = spec.partition(":")[0]
    found = importlib.util.find_spec(module)
    origin = getattr(found, "origin", None)
    if origin is None or not Path(origin).is_file():
        return f"no-file:{module}"
    return hashlib.sha256(Path(origin).read_bytes()).hexdigest()


@dataclass(frozen=True)
class Task:
    """A detector (registry spec + JSON kwargs, ``source`` the hash of its code) on runs
    ``first_run ... + n_runs`` of ``scenario``, thresholded at each of ``thresholds`` (the first is the
    detector's own)."""

    detector: str
    detector_kwargs: str
    scenario: Scenario
    first_run: int
    n_runs: int
    thresholds: tuple[float, ...]
    source: str = ""

    def key(self) -> dict:
        """Everything that changes the numbers of this task (the cache key)."""
        return {"format": RESULT_FORMAT, "suite": SUITE_VERSION, "version": _package_version(),
                "code": code_hash(self.detector),
                "detector": self.detector, "kwargs": self.detector_kwargs, "source": self.source,
                "scenario": self.scenario.definition(), "first_run": self.first_run, "n_runs": self.n_runs,
                "thresholds": [float(t) for t in self.thresholds]}

    @property
    def label(self) -> str:
        return f"{self.detector} on {self.scenario.name}, runs {self.first_run}..{self.first_run + self.n_runs - 1}"


@functools.cache
def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("delay-attack-testbed")
    except PackageNotFoundError:
        return "unknown"


def probe(detector: tuple[str, str], plant: str = "car") -> dict:
    """Build the detector ``(spec, JSON kwargs)`` once for ``plant`` (a key of :data:`delay_env.PLANTS`):
    ``threshold``, ``alarm_on_low`` and ``source`` hash, or the failure."""
    spec, kwargs_json = detector
    try:
        det = load_detector(spec, plant=PLANTS[plant]().plant, **json.loads(kwargs_json))
        threshold = float(det.threshold)
        if not np.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold}")
        return {"status": "ok", "error": None, "threshold": threshold,
                "alarm_on_low": bool(getattr(det, "alarm_on_low", True)), "source": detector_source_hash(spec)}
    except Exception as err:  # noqa: BLE001 - a broken detector is reported, the others go on
        return failure(err)


def probe_on(item: tuple[tuple[str, str], str]) -> dict:
    """:func:`probe` of ``(detector, plant)`` as one argument (the task runners pass one item)."""
    detector, plant = item
    return probe(detector, plant)


def failure(err: BaseException | str) -> dict:
    """A failed result with its error text."""
    text = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
    return {"status": "failed", "error": text}


def run_task(task: Task) -> dict:
    """Simulate the chunk, run the detector, reduce. Never raises for a detector's fault."""
    u, y, onset, x0 = task.scenario.simulate(task.first_run, task.n_runs)
    try:
        det = load_detector(task.detector, plant=task.scenario.plant(), **json.loads(task.detector_kwargs))
        start = time.perf_counter()
        result = det.run(u, y, x0=x0)
        seconds = time.perf_counter() - start
        statistic = check_statistics(result.statistic, y.shape[:2], detector=det)
        low = bool(getattr(det, "alarm_on_low", True))
    except Exception as err:  # noqa: BLE001 - any detector failure is reported, not raised
        return failure(err)
    return {"status": "ok", "error": None, "onset": onset.tolist(), "n_steps": int(y.shape[1]),
            "alarm_on_low": low, "us_per_step": 1e6 * seconds / statistic.size,
            **reduce(statistic, onset, task.thresholds, low)}


def reduce(statistic: np.ndarray, onset: np.ndarray, thresholds, low: bool) -> dict:
    """Reduce a chunk's statistics to per-run numbers.

    - ``pre_records``: the records of the running maximum of the alarm score before the onset, per run a
      list of ``[step, score]`` (each a new maximum): the largest score over any pre-onset window
      ``[0, s)`` is the last record before ``s`` (what calibration needs, for any onset law);
    - per threshold: ``tau``, the first alarm step (``n_steps`` if none), and ``pre_alarms``, the number of
      alarm steps before the onset.

    The score is the statistic, negated when the detector alarms low (larger = more alarming).
    """
    score = -statistic if low else statistic
    n_runs, n_steps = statistic.shape
    before = np.arange(n_steps)[None, :] < onset[:, None]
    running = np.maximum.accumulate(score, axis=1)
    rises = np.ones_like(before)
    rises[:, 1:] = running[:, 1:] > running[:, :-1]
    rows, steps = np.nonzero(rises & before)
    bounds = np.searchsorted(rows, np.arange(n_runs + 1))
    records = [[[int(t), float(v)] for t, v in zip(steps[a:b], running[r, steps[a:b]], strict=True)]
               for r, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True))]
    out = {"pre_records": records, "pre_steps": before.sum(axis=1).tolist(), "tau": [], "pre_alarms": []}
    for threshold in thresholds:
        level = -threshold if low else threshold
        out["tau"].append((running < level).sum(axis=1).tolist())  # the running maximum is monotone
        out["pre_alarms"].append(((score >= level) & before).sum(axis=1).tolist())
    return out
