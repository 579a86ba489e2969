"""What the benchmarks print about the machine they ran on (shared by the scripts)."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe() -> str:
    """CPU model, CPUs visible, OS, Python and the load average (other processes on
    the cores make timings of one run comparable only with each other)."""
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"{cpu_model()}, {os.cpu_count()} CPUs visible, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, load average {load}")
