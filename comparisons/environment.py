"""Describe the machine and package versions a run was made on."""

from __future__ import annotations

import os
import platform
from importlib import metadata

PACKAGES = (
    "qpsolvers",
    "qpsolvers-partition",
    "numpy",
    "scipy",
    "osqp",
    "clarabel",
    "proxsuite",
    "daqp",
    "piqp",
    "highspy",
    "quadprog",
)


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo, else what platform knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe() -> dict:
    """Platform, CPU, usable cores and installed package versions."""
    info = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cores": (
            len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        ),
    }
    for name in PACKAGES:
        try:
            info[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            info[name] = "not installed"
    try:
        import qpsolvers_partition

        info["partition kernel"] = "compiled" if qpsolvers_partition.COMPILED else "numpy"
    except ImportError:
        pass
    return info
