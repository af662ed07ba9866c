"""Run independent tasks serially, in local worker processes, or on a Dask cluster.

Tasks are ``(function, args)`` pairs with module-level functions. Local processes are forked, so
state prepared in the parent before :func:`run_tasks` (compiled conditions, closures) is
inherited without pickling; a Dask cluster receives the arguments by cloudpickle instead.

:func:`run_tasks` takes every task up front; :func:`run_dynamic` asks for the next task only when
a worker is free, after the results finished so far have been handed to the caller, so a task's
arguments can depend on the results of earlier ones.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator, Optional

from .errors import InputError


def run_tasks(function: Callable[..., Any], tasks: Iterable[tuple], *, jobs: int = 1, scheduler: str | None = None) -> Iterator[tuple[tuple, Any]]:
    """Yield ``(args, function(*args))`` as tasks finish (any order).

    ``jobs``: local worker processes (1 = in this process). ``scheduler``: address of a Dask
    scheduler (``tcp://host:8786``) to run on a cluster instead (needs ``gebc[distributed]``).
    """
    tasks = list(tasks)
    if scheduler is not None:
        yield from _run_dask(function, tasks, scheduler)
        return
    if not isinstance(jobs, int) or jobs < 1:
        raise InputError("jobs", f"must be a positive integer, got {jobs!r}")
    if jobs == 1 or len(tasks) <= 1:
        for args in tasks:
            yield args, function(*args)
        return
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        pending = {pool.submit(function, *args): args for args in tasks}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    args = pending.pop(future)
                    yield args, future.result()
        except BaseException:
            for future in pending:
                future.cancel()
            raise


def _exit_with_parent(parent: int) -> None:
    """Worker initializer: end the worker when its parent dies (a ``kill -9`` of ``gebc envelope``
    would otherwise leave the pool's workers waiting forever on their queue)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="gebc-parent-watch").start()


def run_dynamic(function: Callable[..., Any], next_task: Callable[[], Optional[tuple]], *, jobs: int = 1, scheduler: str | None = None) -> Iterator[tuple[tuple, Any]]:
    """Yield ``(args, function(*args))`` as tasks finish, asking ``next_task()`` for the arguments
    of the next task whenever a worker is free; ``None`` means there are no more tasks.

    ``next_task`` is only called between results: every result yielded so far has been consumed
    by the caller (a generator resumes only when asked for the next item), so it may read what
    the caller recorded. At most ``jobs`` tasks run at once (on a Dask cluster: its thread count).
    """
    if scheduler is not None:
        yield from _run_dask_dynamic(function, next_task, scheduler)
        return
    if not isinstance(jobs, int) or jobs < 1:
        raise InputError("jobs", f"must be a positive integer, got {jobs!r}")
    if jobs == 1:
        while (args := next_task()) is not None:
            yield args, function(*args)
        return
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        pending: dict = {}
        try:
            while True:
                while len(pending) < jobs and (args := next_task()) is not None:
                    pending[pool.submit(function, *args)] = args
                if not pending:
                    return
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    args = pending.pop(future)
                    yield args, future.result()
        except BaseException:
            for future in pending:
                future.cancel()
            raise


def _run_dask_dynamic(function: Callable[..., Any], next_task: Callable[[], Optional[tuple]], scheduler: str) -> Iterator[tuple[tuple, Any]]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:  # pragma: no cover - optional extra
        raise InputError("scheduler", "Dask is not installed", "pip install 'gebc[distributed]'") from None
    with Client(scheduler) as client:
        width = max(1, sum(client.nthreads().values()))
        pending: dict = {}
        queue = as_completed()

        def fill() -> None:
            while len(pending) < width and (args := next_task()) is not None:
                future = client.submit(function, *args, pure=False)
                pending[future] = args
                queue.add(future)

        fill()
        while pending:
            future = next(queue)
            args = pending.pop(future)
            yield args, future.result()
            fill()


def _run_dask(function: Callable[..., Any], tasks: list[tuple], scheduler: str) -> Iterator[tuple[tuple, Any]]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:  # pragma: no cover - optional extra
        raise InputError("scheduler", "Dask is not installed", "pip install 'gebc[distributed]'") from None
    with Client(scheduler) as client:
        futures = {client.submit(function, *args, pure=False): args for args in tasks}
        for future in as_completed(futures):
            yield futures[future], future.result()
