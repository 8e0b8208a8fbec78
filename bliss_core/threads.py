"""Thread counts of the numerics: torch intra-op and BLAS threads are process settings; KD-tree (OpenMP)
threads are per calling thread (`chamfer.kdtree_threads`, scoped)."""

from __future__ import annotations

import threading

__all__ = ["set_compute_threads"]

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
