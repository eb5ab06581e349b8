"""The one way the package farms tasks out: any ``concurrent.futures.Executor`` (a process pool, a
Dask ``Client.get_executor()``), or this process when there is none.

Results come back in task order whatever order the tasks finish in, so a computation split into
tasks gives the same numbers as the same computation done here, at any worker count, as long as
each task is itself deterministic (seeded by what it is, never by where or when it runs).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import Executor, as_completed
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def check_executor(executor: Any) -> None:
    """ValueError naming ``executor`` unless it is None or has an executor's ``submit`` and
    ``shutdown`` (a ``concurrent.futures.Executor``, a Dask ``Client.get_executor()``)."""
    if (
        executor is not None
        and not isinstance(executor, Executor)
        and not all(callable(getattr(executor, m, None)) for m in ("submit", "shutdown"))
    ):
        raise ValueError(f"executor: expected a concurrent.futures.Executor, got {type(executor).__name__}")


def run_tasks(
    fn: Callable[[T], R],
    tasks: Sequence[T],
    executor: Executor | None = None,
    on_done: Callable[[int, R], None] | None = None,
) -> list[R]:
    """``[fn(t) for t in tasks]``, on ``executor`` if given; ``on_done(i, result)`` is called in this
    process as each task finishes (progress bars, partial saves). ``fn`` and the tasks must pickle
    when an executor runs them in other processes. The first task to fail raises here, after the
    others are cancelled."""
    if executor is None:
        results = []
        for i, task in enumerate(tasks):
            results.append(fn(task))
            if on_done is not None:
                on_done(i, results[-1])
        return results
    check_executor(executor)
    futures = {executor.submit(fn, task): i for i, task in enumerate(tasks)}
    out: list[Any] = [None] * len(futures)
    try:
        for future in as_completed(futures):
            i = futures[future]
            out[i] = future.result()
            if on_done is not None:
                on_done(i, out[i])
    except BaseException:
        for future in futures:
            future.cancel()
        raise
    return out
