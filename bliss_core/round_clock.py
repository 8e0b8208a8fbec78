"""The seconds a round's work took, over all its attempts.

A round that is killed and resumed reuses what its first attempt computed, so the time of the rerun alone
understates the work (issue 16: 38 s shown for ~163 s of work). `RoundClock` keeps each attempt's seconds per
stage in rounds/NNN/attempts.json, rewritten at every `record` (the rounds record after each stage and each
registered scan), and sums them: a killed attempt counts up to its last record.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from . import tables


class RoundClock:
    """Seconds per stage of this attempt (started at `t0`, a time.perf_counter() value), stored beside those of
    the round's earlier attempts in `path`."""

    def __init__(self, path, t0: float | None = None):
        self.path = Path(path)
        self.t0 = time.perf_counter() if t0 is None else t0
        self.attempt = f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-pid{os.getpid()}"
        self.earlier = self._read()

    def _read(self) -> dict[str, dict[str, float]]:
        try:
            data = json.loads(self.path.read_text())
            return {str(k): {s: float(x) for s, x in v.items()} for k, v in data["attempts"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return {}  # none yet (or unreadable: the earlier attempts are then not counted)

    def record(self, timings: dict[str, float], **running: float) -> dict[str, float]:
        """Store this attempt's `timings` (seconds per finished stage), `running` (seconds of the stage under
        way) and its total so far; return the sums over all attempts, per stage and 'total'."""
        mine = {**{k: float(v) for k, v in timings.items()}, **{k: float(v) for k, v in running.items()},
                "total": time.perf_counter() - self.t0}
        attempts = {**self.earlier, self.attempt: mine}
        with tables.atomic_open(self.path) as f:
            f.write((json.dumps({"attempts": attempts}, indent=2, sort_keys=True) + "\n").encode())
        keys = {k for a in attempts.values() for k in a}
        return {k: sum(a.get(k, 0.0) for a in attempts.values()) for k in sorted(keys)}

    @property
    def n_attempts(self) -> int:
        return len(self.earlier) + 1
