"""Content-addressed results cache: one strict-JSON file per finished task, verified on every read.

The file name is a digest of the task's key (:meth:`experiments.board.work.Task.key`: declared versions,
installed numerical packages, the scenario's full definition and every parameter that changes a number). Every entry
carries a SHA-256 checksum of its key and result; a corrupt, truncated, edited or foreign entry is a miss
with a :class:`CacheWarning` naming the file. Writes go to a per-process temporary file and are renamed into
place (atomic), so an interrupted run loses nothing finished and two processes sharing a directory never
see a half-written entry. Only successful results are stored: failures are always recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path


class CacheWarning(UserWarning):
    """A cache entry could not be used (it is recomputed)."""


def canonical(value) -> str:
    """The canonical JSON text of a key or entry (sorted keys, no spaces, strict)."""
    return json.dumps(value, sort_keys=True, allow_nan=False, separators=(",", ":"))


def digest(value) -> str:
    """SHA-256 of :func:`canonical` of ``value``."""
    return hashlib.sha256(canonical(value).encode()).hexdigest()


def checksum(key: dict, result: dict) -> str:
    """SHA-256 of the canonical text of ``[key, result]``."""
    return _checksum_of(canonical(key), canonical(result))


def _checksum_of(key_text: str, result_text: str) -> str:
    """:func:`checksum` from the canonical texts of the key and the result."""
    return hashlib.sha256(f"[{key_text},{result_text}]".encode()).hexdigest()


def stored_checksum(text: str, key) -> str | None:
    """:func:`checksum` of an entry as :meth:`ResultCache.put` writes it, from its text (``key`` its parsed
    key): the result's canonical text is a slice of the entry's, so only the (small) key is encoded again.
    None for a text not in that layout (an edited entry is then checked by encoding its result)."""
    start, key_text = '{"checksum":"', canonical(key)
    middle = '","key":' + key_text + ',"result":'
    at = len(start) + 64  # after the checksum's hex digits
    if not (text.startswith(start) and text.startswith(middle, at) and text.endswith("}")):
        return None
    return _checksum_of(key_text, text[at + len(middle):-1])


class ResultCache:
    """Task results under ``root``; :meth:`get` returns None for a task not done yet (or not usable)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, task) -> Path:
        name = getattr(task, "cache_name", None) or task.scenario.name
        return self.root / f"{name}-{digest(task.key())[:32]}.json"

    def get(self, task) -> dict | None:
        path = self.path(task)
        if not path.exists():
            return None
        key = task.key()
        try:
            text = path.read_text()
            stored = json.loads(text)
            ok = isinstance(stored, dict) and (stored.get("checksum") == stored_checksum(text, stored["key"])
                                               or stored.get("checksum") == checksum(stored["key"], stored["result"]))
        except (OSError, ValueError, KeyError, TypeError) as err:
            return self._reject(path, f"unreadable ({type(err).__name__}: {err})")
        if not ok:
            return self._reject(path, "its checksum does not match its content (edited or damaged)")
        if stored["key"] != key:
            return self._reject(path, "it belongs to another task")
        return stored["result"]

    def put(self, task, result: dict) -> None:
        """Store a successful result atomically (failures are not cached)."""
        if result.get("status") != "ok":
            return
        key_text, result_text = canonical(task.key()), canonical(result)
        # canonical({"checksum": ..., "key": ..., "result": ...}), the result encoded once
        text = f'{{"checksum":"{_checksum_of(key_text, result_text)}","key":{key_text},"result":{result_text}}}'
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=f".tmp-{os.getpid()}-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, self.path(task))  # atomic: a reader sees the old file or the whole new one
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @staticmethod
    def _reject(path: Path, why: str) -> None:
        warnings.warn(f"cache entry {path} is not used: {why}; recomputing it", CacheWarning, stacklevel=3)
        return None
