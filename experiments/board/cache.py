"""Results cache: one JSON file per task, written atomically, so an interrupted run loses nothing finished."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

from experiments.board.work import Task


class ResultCache:
    """Task results under ``root``; ``get`` returns None for a task not done yet."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, task: Task) -> Path:
        digest = hashlib.sha256(json.dumps(task.key(), sort_keys=True).encode()).hexdigest()[:24]
        return self.root / f"{task.scenario.name}-{digest}.json"

    def get(self, task: Task) -> dict | None:
        path = self.path(task)
        if not path.exists():
            return None
        with open(path) as f:
            stored = json.load(f)
        return stored["result"] if stored.get("key") == task.key() else None

    def put(self, task: Task, result: dict) -> None:
        path = self.path(task)
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=".tmp-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump({"key": task.key(), "result": result}, f)
        os.replace(tmp, path)  # atomic: a reader sees the old file or the whole new one
