"""Isolated worker processes: a task that hangs past its timeout or kills its process fails alone.

:class:`IsolatedPool` keeps ``workers`` long-lived processes (started from a forkserver that has already
imported the board, so a replacement starts in milliseconds). Each runs one task at a time; the parent
waits on their pipes and process sentinels together. A worker that dies (``os._exit``, a segfault, the
OOM killer) or exceeds ``timeout`` seconds is killed and replaced, and its task yields a failure text
instead of a result; the other tasks go on. Workers ignore Ctrl-C: the parent stops them at once.

A task may declare an ``affinity`` (any hashable, e.g. the chunk of runs it simulates): a free worker takes
the next task of its last task's affinity, else the first task whose affinity no other worker holds, so that
what a worker keeps from one task (a simulated chunk) serves the next ones of the same affinity.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.connection import Connection, wait
from typing import Any

import numba

#: Seconds between checks of the running tasks' clocks.
POLL_S = 0.2


class TaskFailure(str):
    """Why a task produced no result (a worker crash, a timeout, an exception outside the task's own
    error handling)."""


def _worker_loop(conn: Connection, threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the workers
    # numba's parallel kernels take a multiprocessing lock at their first launch when the start method is a
    # fork variant; a worker killed later would leak it (a resource-tracker warning at exit). A worker
    # starts no processes itself, so its start method only decides that lock: a plain one.
    multiprocessing.set_start_method("spawn", force=True)
    # the workers share the cores: a worker's parallel kernels get its share (two workers with two threads
    # each on two cores made the stress test's per-step streaming updates 2-3 times slower)
    numba.set_num_threads(max(1, min(threads, numba.get_num_threads())))  # a fresh process: all threads
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message is None:
            return
        fn, arg = message
        try:
            conn.send((True, fn(arg)))
        except BaseException as err:  # noqa: BLE001 - reported to the parent as the task's failure
            line = traceback.format_exception_only(type(err), err)[-1].strip()
            conn.send((False, f"{line} (raised outside the detector's error handling)"))


def affinity_of(task) -> Any:
    """A task's ``affinity`` attribute (None when it has none)."""
    return getattr(task, "affinity", None)


def group_by_affinity(tasks: Iterable[Any]) -> dict[Any, list]:
    """The tasks of each affinity in their given order, affinities in order of first appearance."""
    groups: dict[Any, list] = {}
    for task in tasks:
        groups.setdefault(affinity_of(task), []).append(task)
    return groups


class _Queue:
    """The tasks to run, taken by affinity (:meth:`take`)."""

    def __init__(self, tasks: Iterable[Any]) -> None:
        self.groups = {key: group[::-1] for key, group in group_by_affinity(tasks).items()}  # popped from the end

    def take(self, last: Any, held: set) -> Any:
        """The next task for a worker whose last task had affinity ``last``, others holding ``held``."""
        if not self.groups:
            return None
        if last is None or last not in self.groups:
            last = next((key for key in self.groups if key not in held), next(iter(self.groups)))
        group = self.groups[last]
        task = group.pop()
        if not group:
            del self.groups[last]
        return task


class _Worker:
    def __init__(self, context, threads: int) -> None:
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_worker_loop, args=(child, threads), daemon=True)
        self.process.start()
        child.close()
        self.task: Any = None
        self.last: Any = None  # the affinity of its last task
        self.started = 0.0

    def give(self, fn, task) -> None:
        self.task, self.last = task, affinity_of(task)
        self.started = time.monotonic()
        self.conn.send((fn, task))

    def stop(self, graceful: bool = True) -> None:
        """End the process: ask an idle worker to exit (then wait briefly), kill a busy or stuck one."""
        if graceful and self.task is None and self.process.is_alive():
            try:
                self.conn.send(None)
                self.process.join(timeout=1.0)
            except (BrokenPipeError, OSError):
                pass
        if self.process.is_alive():
            self.process.kill()
        self.process.join(timeout=5)
        self.conn.close()


class IsolatedPool:
    """Run ``fn(task)`` for many tasks on ``workers`` isolated processes.

    Parameters
    ----------
    workers : number of worker processes, >= 1.
    timeout : seconds a single task may run before its worker is killed (None: no limit).
    preload : modules the forkserver imports once, so that every worker starts warm.
    """

    def __init__(self, workers: int, timeout: float | None = None, preload: tuple[str, ...] = ()) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers, self.timeout = workers, timeout
        # forkserver: forking a process whose numba kernels started OpenMP threads is unsafe
        self.context = multiprocessing.get_context("forkserver")
        if preload:
            self.context.set_forkserver_preload(list(preload))

    def map_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any],
                      skip: Callable[[Any], str | None] | None = None) -> Iterator[tuple[Any, Any]]:
        """Yield ``(task, fn(task))`` as tasks finish, or ``(task, TaskFailure(why))``; a task for which
        ``skip(task)`` gives a cause when its turn comes is not run but yields that cause. Tasks run in the
        given order, except that a free worker first takes the tasks of its last task's affinity."""
        todo = _Queue(tasks)
        n_tasks = sum(len(group) for group in todo.groups.values())
        pool: list[_Worker] = []
        skipped: list[tuple[Any, TaskFailure]] = []

        def next_task(worker: _Worker):
            held = {w.last for w in pool if w is not worker and w.task is not None}
            while (task := todo.take(worker.last, held)) is not None:
                if skip is None or (cause := skip(task)) is None:
                    return task
                skipped.append((task, TaskFailure(cause)))
            return None

        size = min(self.workers, n_tasks)
        threads = max(1, (os.cpu_count() or 1) // max(1, size))  # the workers' share of the cores
        try:
            pool = [_Worker(self.context, threads) for _ in range(size)]
            for worker in pool:
                task = next_task(worker)
                if task is not None:
                    worker.give(fn, task)
            while any(w.task is not None for w in pool) or skipped:
                yield from skipped
                skipped.clear()
                busy = [w for w in pool if w.task is not None]
                ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=POLL_S)
                for k, worker in enumerate(pool):
                    if worker.task is None:
                        continue
                    outcome, broken = self._outcome(worker, ready)
                    if outcome is None:
                        continue
                    task, worker.task = worker.task, None
                    if broken:
                        worker.stop(graceful=False)
                        worker = pool[k] = _Worker(self.context, threads)
                    failed = isinstance(outcome, TaskFailure)
                    if failed:  # the consumer hears of a failure first: it may make ``skip`` fail the next tasks
                        yield task, outcome
                    following = next_task(worker)
                    if following is not None:
                        worker.give(fn, following)
                    if not failed:  # once the worker has its next task: it works while the consumer stores this
                        yield task, outcome
        finally:  # also on Ctrl-C or when the consumer stops early: busy workers are killed at once
            for worker in pool:
                worker.stop()

    def _outcome(self, worker: _Worker, ready: list) -> tuple[Any, bool]:
        """``(result or TaskFailure, whether the worker must be replaced)``, or ``(None, False)`` if running."""
        if worker.conn in ready:
            try:
                ok, value = worker.conn.recv()
                return (value if ok else TaskFailure(value)), False
            except (EOFError, OSError):
                pass  # it died while sending
        if not worker.process.is_alive():
            code = worker.process.exitcode
            return TaskFailure(f"the worker process died (exit code {code}) while running this task"), True
        if self.timeout is not None and time.monotonic() - worker.started > self.timeout:
            return TaskFailure(f"timed out after {self.timeout:g} s (--task-timeout); its worker was stopped"), True
        return None, False
