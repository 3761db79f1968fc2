"""Lazily evaluated tasks on an optional thread pool (multiview/executor.py)."""

from __future__ import annotations

import threading

import pytest

from supportmap.multiview.executor import Tasks


@pytest.mark.parametrize("helpers", [0, 1, 2])
def test_results_in_order_whatever_the_helpers(helpers):
    with Tasks(helpers) as tasks:
        squares = tasks.map(lambda x: x * x, range(20))
        sums = [tasks.submit(lambda a, b: a + b, k, 1) for k in range(5)]
        assert [t.result() for t in squares] == [x * x for x in range(20)]
        assert [t.result() for t in sums] == [1, 2, 3, 4, 5]
        assert squares[3].result() == 9  # asked again: the same value, not a second run


def test_without_helpers_nothing_runs_before_it_is_asked_for():
    ran = []
    with Tasks(0) as tasks:
        a = tasks.submit(lambda: ran.append("a") or "a")
        b = tasks.submit(lambda: ran.append("b") or "b")
        assert ran == []
        assert b.result() == "b" and ran == ["b"]
        assert a.result() == "a" and ran == ["b", "a"]
        assert a.result() == "a" and ran == ["b", "a"]


def test_each_task_runs_once_and_the_waiting_caller_runs_later_tasks():
    calls: dict[int, int] = {}
    threads: set[str] = set()
    lock = threading.Lock()
    release = threading.Event()
    started = threading.Event()

    def slow() -> str:
        started.set()
        release.wait(timeout=30)
        return "slow"

    def quick(k: int) -> int:
        with lock:
            calls[k] = calls.get(k, 0) + 1
            threads.add(threading.current_thread().name)
        if k == 9:
            release.set()  # the last queued task lets the helper's task finish
        return k

    with Tasks(1) as tasks:
        first = tasks.submit(slow)
        started.wait(timeout=30)  # the helper holds the first task
        rest = tasks.map(quick, range(10))
        # waiting for the helper's task, the caller runs the queued ones meanwhile (the helper is busy)
        assert first.result() == "slow"
        assert [t.result() for t in rest] == list(range(10))
    assert calls == {k: 1 for k in range(10)}
    assert threads == {threading.current_thread().name}  # the helper was held by the first task throughout


@pytest.mark.parametrize("helpers", [0, 1])
def test_an_exception_reaches_the_caller_that_asks(helpers):
    def fail() -> None:
        raise KeyError("region 7")

    with Tasks(helpers) as tasks:
        bad = tasks.submit(fail)
        good = tasks.submit(lambda: 4)
        with pytest.raises(KeyError, match="region 7"):
            bad.result()
        assert good.result() == 4


def test_negative_helpers_rejected():
    with pytest.raises(ValueError, match="helper threads"):
        Tasks(-1)
