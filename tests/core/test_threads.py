"""bliss_core.threads.done_in_threads: a step over many items on worker threads."""

import threading
import time

import pytest

from bliss_core.threads import done_in_threads


@pytest.mark.parametrize("workers", [1, 3])
def test_every_item_is_done_once_and_comes_back_with_its_result(workers):
    seen = []

    def step(x):
        seen.append(x)
        time.sleep(0.01 * (x % 3))  # finish out of order
        return x * x

    done = dict(done_in_threads(step, list(range(10)), workers))
    assert done == {i: i * i for i in range(10)} and sorted(seen) == list(range(10))


def test_the_steps_run_side_by_side_on_the_workers():
    names = set()

    def step(x):
        names.add(threading.current_thread().name)
        time.sleep(0.05)
        return x

    assert sorted(i for i, _ in done_in_threads(step, list(range(4)), 2)) == [0, 1, 2, 3]
    assert len(names) == 2 and threading.current_thread().name not in names


def test_a_failing_step_raises_and_what_was_done_is_kept():
    kept = []

    def step(x):
        if x == 3:
            raise ValueError("item 3 is bad")
        kept.append(x)  # a step keeps its own result, as the calibration's registrations do
        return x

    with pytest.raises(ValueError, match="item 3"):
        for _ in done_in_threads(step, list(range(4)), 2):
            pass
    assert sorted(kept) == [0, 1, 2]
