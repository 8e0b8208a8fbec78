"""Thread counts of the numerics: torch intra-op and BLAS threads are process settings; KD-tree (OpenMP)
threads are per calling thread (`chamfer.kdtree_threads`, scoped). `done_in_threads` runs a step over many
items on worker threads, as the rounds' task runner does (numpy, torch and open3d release the GIL)."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Callable, Iterator, Sequence

__all__ = ["done_in_threads", "set_compute_threads"]

_lock = threading.Lock()
_blas: dict = {}


def set_compute_threads(n: int) -> None:
    """Set torch's intra-op threads and the BLAS threads of this whole process to n, and keep them: it is
    process setup (once at a run's or a worker process's start), not scoped, because parallel workers share
    the setting and restoring it under a running peer would change that peer's threads. With W parallel
    workers, n = 1 keeps W threads busy. Calling it again with the same n does nothing."""
    import torch

    with _lock:
        if _blas.get("n") != n:
            try:
                from threadpoolctl import threadpool_limits

                threadpool_limits(limits=n, user_api="blas")  # process-wide, on purpose (no context)
            except ImportError:  # pragma: no cover - threadpoolctl is a dependency
                pass
            _blas["n"] = n
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def done_in_threads(step: Callable, items: Sequence, workers: int) -> Iterator[tuple[object, object]]:
    """(item, step(item)) for every one of `items`, each as it is done, on up to `workers` threads (in order, on
    the calling thread, with one). A step that raises stops the rest: what is running finishes, the error is
    raised here, so a step that keeps its own result loses nothing that was done."""
    if workers <= 1 or len(items) <= 1:
        for item in items:
            yield item, step(item)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(step, item): item for item in items}
        try:
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:
            for future in futures:
                future.cancel()
