"""Shared helpers of the benchmarks: the machine they ran on, medians, and the demo workspace."""

from pathlib import Path

import numpy as np

from bliss_core.report import machine_info

PROJECT = Path(__file__).resolve().parents[1]


def machine(libraries: str = "") -> str:
    """The CPU, core count, python, commit and load average (plus `libraries`, a benchmark's own versions)."""
    m = machine_info(PROJECT)
    return (f"{m['cpu']}; nproc {m['cores']}; python {m['python']}; commit {m['commit']}; "
            f"load average at start {m['load_average'][0]:.2f}" + (f"; {libraries}" if libraries else ""))


def median(values) -> float:
    return float(np.median(np.asarray(values, dtype=float)))
