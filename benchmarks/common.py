"""Shared helpers of the benchmarks: the machine they ran on, medians, and the demo workspace."""

import os
import platform
import subprocess
from pathlib import Path

import numpy as np

from bliss_core.report import cpu_model

PROJECT = Path(__file__).resolve().parents[1]


def machine(libraries: str = "") -> str:
    """The CPU, core count, python, commit and load average (plus `libraries`, a benchmark's own versions)."""
    cpu = cpu_model()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=PROJECT, capture_output=True,
                            text=True).stdout.strip()
    load = os.getloadavg()[0]
    return (f"{cpu}; nproc {os.cpu_count()}; python {platform.python_version()}; commit {commit}; "
            f"load average at start {load:.2f}" + (f"; {libraries}" if libraries else ""))


def median(values) -> float:
    return float(np.median(np.asarray(values, dtype=float)))
