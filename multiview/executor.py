"""Lazily evaluated tasks on an optional thread pool: speed machinery kept out of the algorithms.

A step queues the independent work it will need (``Tasks.submit``) in the order it will need it,
then asks for each result (``Task.result``). Helper threads run the queue from its front; a caller
that asks for a result not begun runs it itself, and a caller waiting on a result a helper is
running runs the next task nobody has begun meanwhile. With no helpers every task runs when its
result is first asked for. Results do not depend on the number of helpers as long as the tasks
are pure (they read shared inputs and write nothing shared).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, TypeVar

T = TypeVar("T")
A = TypeVar("A")


class Task(Generic[T]):
    """One queued call; ``result`` evaluates it exactly once, on a helper thread or on an asking one."""

    def __init__(self, tasks: "Tasks", index: int, fn: Callable[[], T], future: Future | None) -> None:
        self._tasks, self._index, self._fn, self._future = tasks, index, fn, future
        self._claimed = False          # an asking thread runs (or ran) it
        self._finished = threading.Event()
        self._value: object = None
        self._error: BaseException | None = None

    def _claim(self) -> bool:
        """Claim the task for the calling thread: True when no helper and no other thread has begun it."""
        with self._tasks._lock:
            if self._claimed or (self._future is not None and not self._future.cancel()):
                return False
            self._claimed = True
            return True

    def _run(self) -> None:
        """Run the claimed task here, keeping its value or its exception for ``result``."""
        try:
            self._value = self._fn()
        except BaseException as exc:  # re-raised by result(), in the thread that asks for it
            self._error = exc
        finally:
            self._finished.set()

    def result(self) -> T:
        """The call's return value (its exception re-raised), waiting only when nothing else is left to run."""
        while not self._claimed:
            if self._claim():
                self._run()
            elif self._claimed:
                break  # another asking thread took it first
            elif self._future.done():
                return self._future.result()
            else:  # a helper runs it: meanwhile run the next task nobody has begun
                later = self._tasks._next_unclaimed(self._index + 1)
                if later is None:
                    return self._future.result()
                later._run()
        self._finished.wait()
        if self._error is not None:
            raise self._error
        return self._value  # type: ignore[return-value]


class Tasks:
    """A queue of tasks run by ``helpers`` threads and by the threads that wait for their results.

    Use as a context manager: on exit the tasks nobody began are dropped and the helpers joined.
    """

    def __init__(self, helpers: int = 0, name: str = "tasks") -> None:
        if helpers < 0:
            raise ValueError(f"helper threads must be >= 0, got {helpers}")
        self._pool = ThreadPoolExecutor(helpers, thread_name_prefix=name) if helpers else None
        self._queue: list[Task] = []
        self._lock = threading.Lock()

    def submit(self, fn: Callable[..., T], *args: object) -> Task[T]:
        """Queue ``fn(*args)``; its result is asked for with ``Task.result``."""
        call = (lambda: fn(*args)) if args else fn
        future = self._pool.submit(call) if self._pool is not None else None
        task = Task(self, len(self._queue), call, future)
        self._queue.append(task)
        return task

    def map(self, fn: Callable[[A], T], items: Iterable[A]) -> list[Task[T]]:
        """``submit(fn, item)`` for each item, in order."""
        return [self.submit(fn, item) for item in items]

    def _next_unclaimed(self, start: int) -> Task | None:
        """The first task from ``start`` on that no thread has begun, claimed for the caller (None: all begun)."""
        return next((t for t in self._queue[start:] if t._future is not None and t._claim()), None)

    def close(self) -> None:
        """Drop the tasks nobody began and join the helpers."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "Tasks":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
