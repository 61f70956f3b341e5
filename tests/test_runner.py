"""The runner of the stages (hdrsff.runner): the same stages give the same outputs whether they run
in this thread or each on threads of its own, whole-stack stages see every slice, background stages
run beside the others, and an error in any stage reaches the caller."""
from __future__ import annotations

import threading
import time

import pytest

from hdrsff.runner import Stage, Timer, Work, run


class Square(Stage):
    name = "square"
    threads = 2

    def push(self, work, item):
        time.sleep(0.01 if item % 3 == 0 else 0.0)  # out-of-order completion on two threads
        return [item * item]


class Pairs(Stage):
    """Passes on each item with the one before it; the last one alone at the end (a look-ahead)."""

    name = "pairs"

    def __init__(self):
        self.last = None

    def push(self, work, item):
        out = [] if self.last is None else [(self.last, item)]
        self.last = item
        return out

    def finish(self, work):
        return [(self.last, None)]


class Collect(Stage):
    name = "collect"
    threads = 0

    def push(self, work, item):
        work.got.append((item, threading.current_thread().name))
        return []


class Total(Stage):
    name = "total"
    whole_stack = True

    def finish(self, work):
        work.total = len(work.got)
        return []


def _work():
    w = Work(options=None)
    w.got = []
    return w


@pytest.mark.parametrize("threaded", [False, True])
def test_the_same_stages_give_the_same_items_in_order(threaded):
    w = run([Square(), Pairs(), Collect(), Total()], _work(), range(7), threaded=threaded)
    items = [it for it, _ in w.got]
    assert items == [(0, 1), (1, 4), (4, 9), (9, 16), (16, 25), (25, 36), (36, None)]
    assert w.total == 7  # the whole-stack stage ran after every slice was collected
    # a stage with threads = 0 folds the items in the caller's thread either way
    assert {name for _, name in w.got} == {threading.current_thread().name}


def test_threaded_stages_run_on_their_own_threads():
    seen = []

    class Where(Stage):
        def push(self, work, item):
            seen.append(threading.current_thread().name)
            return [item]

    run([Where(), Collect()], _work(), range(3), threaded=True)
    assert seen and all(name.startswith("hdrsff-stage") for name in seen)
    seen.clear()
    run([Where(), Collect()], _work(), range(3), threaded=False)
    assert set(seen) == {threading.current_thread().name}


def test_a_background_stage_runs_beside_the_later_ones_and_is_waited_for():
    started, release = threading.Event(), threading.Event()

    class Slow(Stage):
        whole_stack = True
        background = True

        def finish(self, work):
            started.set()
            assert release.wait(5)
            work.slow_done = True
            return []

    class Later(Stage):
        whole_stack = True

        def finish(self, work):
            assert started.wait(5)
            work.later_ran_while_slow_was_running = not getattr(work, "slow_done", False)
            release.set()
            return []

    w = run([Slow(), Later()], _work())
    assert w.later_ran_while_slow_was_running and w.slow_done


@pytest.mark.parametrize("threaded", [False, True])
def test_an_error_in_any_stage_reaches_the_caller(threaded):
    class Boom(Stage):
        def push(self, work, item):
            if item == 9:
                raise ValueError("bad slice 3")
            return [item]

    with pytest.raises(ValueError, match="bad slice 3"):
        run([Square(), Boom(), Collect()], _work(), range(6), threaded=threaded)


def test_timer_sums_a_stage_over_its_calls_from_several_threads():
    t = Timer()

    def work():
        for _ in range(20):
            t.add("focus", 0.5)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert t.t == {"focus": pytest.approx(40.0)}


def test_pool_stage_passes_each_result_on_without_waiting_for_more_input():
    """A pool stage (the merge, the focus maps) gives out result k as soon as it is done: the input
    that follows it is produced only once result k has been received (a camera that waits for
    nothing, here the test), which would deadlock a stage that waits for later inputs first."""
    import threading

    from hdrsff.runner import _pool

    got_first = threading.Event()

    def source():
        yield 0
        assert got_first.wait(10), "the pool stage held result 0 back until more input came"
        yield 1
        yield 2

    out = []
    for v in _pool(source(), lambda x: [x * 10], None, 2):
        out.append(v)
        got_first.set()
    assert out == [0, 10, 20]


def test_pool_stage_keeps_order_and_raises_errors():
    import time as _time

    from hdrsff.runner import _pool

    def slow_first(x):
        _time.sleep(0.05 if x == 0 else 0.0)
        return [x]

    assert list(_pool(iter(range(6)), slow_first, None, 2)) == list(range(6))

    def boom(x):
        if x == 3:
            raise ValueError("bad slice 3")
        return [x]

    with pytest.raises(ValueError, match="bad slice 3"):
        list(_pool(iter(range(6)), boom, None, 2))
