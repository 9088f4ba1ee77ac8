"""Where the board's tasks run: in this process, on isolated local worker processes, or on a Dask cluster;
and :func:`execute`, which serves finished tasks from the cache and caches what it computes.

A backend is a ``submit(fn, args, skip=None)`` that yields ``(arg, fn(arg))`` as each task finishes, or
``(arg, TaskFailure(why))`` when a task produced no result (its worker died, it timed out) or was skipped:
before it starts a task, a backend asks ``skip(arg)``, and a cause it returns fails the task at once
(:class:`FailFast`: after a detector's first timeout or worker death, its other tasks are not run).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from typing import Any, NoReturn

from tqdm.auto import tqdm

from delay_env.arguments import progress_disabled
from experiments.board.cache import ResultCache
from experiments.board.pool import IsolatedPool, TaskFailure, group_by_affinity
from experiments.board.work import failure

#: Default per-task limit: a default chunk takes well under a second, so this only catches hangs.
DEFAULT_TASK_TIMEOUT_S = 600.0

#: Seconds between the plain progress lines a piped log (CI, ``nohup``) gets instead of a bar.
LOG_EVERY_S = 60.0

#: ``skip(arg)``: why a task must not run (it fails with that cause), or None.
Skip = Callable[[Any], "str | None"]
#: ``submit(fn, args, skip=None)`` yields ``(arg, fn(arg))`` (or ``(arg, TaskFailure)``) as each finishes.
Submit = Callable[..., Iterator[tuple]]


def run_every_task(arg) -> None:
    """The ``skip`` of a backend given none: no task is skipped."""
    return None


def task_group(arg) -> str | None:
    """The detector a task belongs to (its ``detector`` and ``detector_kwargs``; a probe's ``(detector,
    plant)`` item), whose other tasks :class:`FailFast` fails after its first timeout or worker death."""
    if isinstance(arg, tuple) and arg and isinstance(arg[0], tuple):
        arg = dict(zip(("detector", "detector_kwargs"), arg[0], strict=False))
    else:
        arg = vars(arg) if hasattr(arg, "__dict__") else {}
    detector, kwargs = arg.get("detector"), arg.get("detector_kwargs")
    return detector if kwargs in (None, "", "{}") or detector is None else f"{detector} {kwargs}"


class FailFast:
    """After a detector's first timeout or worker death (a :class:`TaskFailure`), every remaining task of that
    detector (:func:`task_group`) fails at once with the same cause, in this and later :func:`execute` calls
    that share the object; one line on the console says so."""

    def __init__(self) -> None:
        self.causes: dict[str, str] = {}

    def skip(self, arg) -> str | None:
        group = task_group(arg)
        return None if group is None else self.causes.get(group)

    def record(self, arg, failure: str) -> None:
        group = task_group(arg)
        if group is None or group in self.causes:
            return
        self.causes[group] = f"{failure} (on {getattr(arg, 'label', arg)}; its other tasks were not run)"
        tqdm.write(f"FAILED {group}: {failure}; failing its remaining tasks at once", file=sys.stderr)


def in_process() -> Submit:
    """Run every task in this process, one after the other (tests, debugging: no isolation)."""
    def submit(fn, args, skip: Skip = run_every_task):
        for arg in args:
            cause = skip(arg)
            yield arg, (TaskFailure(cause) if cause is not None else fn(arg))
    return submit


def process_pool(workers: int, timeout: float | None = DEFAULT_TASK_TIMEOUT_S,
                 preload: tuple[str, ...] = ("experiments.board.work",)) -> Submit:
    """Run tasks on ``workers`` isolated processes (:class:`~experiments.board.pool.IsolatedPool`) started
    from a forkserver that imported ``preload``."""
    pool = IsolatedPool(workers, timeout, preload=preload)
    return pool.map_unordered


def dask_cluster(client, timeout: float | None = DEFAULT_TASK_TIMEOUT_S) -> Submit:
    """Run tasks on a Dask distributed client. A task that raises, or whose worker keeps dying, fails alone;
    a task processing longer than ``timeout`` is cancelled and its worker restarted."""
    from distributed import wait as dask_wait

    def submit(fn, args, skip: Skip = run_every_task):
        futures = {}
        for arg in args:
            cause = skip(arg)
            if cause is None:
                futures[client.submit(fn, arg, pure=False)] = arg
            else:
                yield arg, TaskFailure(cause)
        running_since: dict[tuple[str, str], float] = {}  # (task key, worker): first seen processing
        pending = set(futures)
        last_progress = time.monotonic()
        while pending:
            skipped = {f: cause for f in pending if (cause := skip(futures[f])) is not None}
            if skipped:  # a running task cannot be cancelled: its worker is restarted
                keys = {f.key for f in skipped}
                busy = [worker for worker, running in client.processing().items() if keys & set(running)]
                for future, cause in skipped.items():
                    future.cancel()
                    pending.discard(future)
                    yield futures[future], TaskFailure(cause)
                _restart(client, busy)
            try:
                done, pending = dask_wait(pending, timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            if done:
                last_progress = time.monotonic()
            for future in done:
                try:
                    yield futures[future], future.result()
                except Exception as err:  # noqa: BLE001 - KilledWorker, a worker-side import error, ...
                    yield futures[future], TaskFailure(f"{type(err).__name__}: {err}")
            if timeout is None or not pending:
                continue
            now = time.monotonic()
            processing = client.processing()
            if not any(processing.values()) and now - last_progress > timeout:
                # nothing runs anywhere (e.g. no worker left): the rest would wait forever
                for future in pending:
                    future.cancel()
                    yield futures[future], TaskFailure(f"no Dask worker ran it within {timeout:g} s "
                                                       "(--task-timeout)")
                return
            by_key = {f.key: f for f in pending}
            for worker, keys in processing.items():
                for key in keys:
                    if key in by_key and now - running_since.setdefault((key, worker), now) > timeout:
                        future = by_key.pop(key)
                        future.cancel()
                        pending.discard(future)
                        _restart(client, [worker])
                        yield futures[future], TaskFailure(f"timed out after {timeout:g} s (--task-timeout); "
                                                           "its worker was restarted")
    return submit


def _restart(client, workers: list) -> None:
    """Restart Dask workers, best effort (one may already be gone or restarting)."""
    if not workers:
        return
    try:
        client.restart_workers(workers, raise_for_error=False)
    except Exception:  # noqa: BLE001, S110
        pass


def backend(scheduler: str | None, workers: int, timeout: float | None,
            preload: tuple[str, ...] = ("experiments.board.work",)):
    """``(submit, client)`` of a command: a Dask client on ``scheduler`` (close it when done), or ``workers``
    local isolated processes (client None)."""
    if scheduler:
        from distributed import Client

        client = Client(scheduler)
        return dask_cluster(client, timeout), client
    return process_pool(workers, timeout, preload), None


def stop_interrupted(cache: ResultCache | None, what: str) -> NoReturn:
    """After Ctrl-C: say where the finished ``what`` (chunks, tasks, ...) are kept and exit with status 130."""
    where = "nothing is cached (--no-cache)" if cache is None else f"finished {what} are cached in {cache.root}"
    print(f"\ninterrupted: {where}; rerun the same command to resume", file=sys.stderr)
    raise SystemExit(130)


def execute(fn, args: list, cache: ResultCache | None, submit: Submit, progress: bool, description: str,
            fail_fast: FailFast | None = None) -> dict:
    """Results of ``fn`` on ``args``: from the cache, or computed by ``submit`` (cached as each one
    finishes, failures never). ``fail_fast`` (a new one if None; share one across calls) fails a detector's
    remaining tasks at once after its first timeout or worker death."""
    fail_fast = FailFast() if fail_fast is None else fail_fast
    results = {}
    todo = []
    for arg in args:
        hit = cache.get(arg) if cache is not None else None
        if hit is None:
            todo.append(arg)
        else:
            results[arg] = hit
    # the tasks of one affinity (a board chunk: every detector on the same runs) one after the other
    todo = [arg for group in group_by_affinity(todo).values() for arg in group]
    log = LogLines(description, len(args), len(results)) if progress and not sys.stderr.isatty() else None
    with tqdm(total=len(args), initial=len(results), desc=description, unit="task",
              disable=progress_disabled(progress)) as bar:
        for arg, result in submit(fn, todo, fail_fast.skip):
            if isinstance(result, TaskFailure):
                fail_fast.record(arg, str(result))
                result = failure(str(result))
            if cache is not None:
                cache.put(arg, result)
            results[arg] = result
            bar.update()
            if log is not None:
                log.update(len(results))
    return results


class LogLines:
    """Progress for a log without a terminal: a line on stderr at most every :data:`LOG_EVERY_S` seconds and
    at the end, with the tasks done, those served from the cache, the time spent and an estimate of the rest."""

    def __init__(self, description: str, total: int, cached: int, every_s: float = LOG_EVERY_S) -> None:
        self.description, self.total, self.cached, self.every_s = description, total, cached, every_s
        self.start = self.last = time.monotonic()

    def update(self, done: int) -> None:
        now = time.monotonic()
        if now - self.last < self.every_s and done < self.total:
            return
        self.last = now
        computed, elapsed = done - self.cached, now - self.start
        left = "" if done >= self.total or computed <= 0 else \
            f", about {_minutes(elapsed / computed * (self.total - done))} left"
        print(f"{self.description}: {done}/{self.total} tasks ({self.cached} from the cache), "
              f"{_minutes(elapsed)}{left}", file=sys.stderr, flush=True)


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"
