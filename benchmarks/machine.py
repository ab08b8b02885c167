"""A description of the machine a benchmark ran on: CPU, cores, load and library versions."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import sys
from pathlib import Path

# Distribution names of the libraries whose versions shape the numbers.
_PACKAGES = {
    "numpy": "numpy",
    "msgpack": "msgpack",
    "zenoh": "eclipse-zenoh",
    "pymunk": "pymunk",
    "torch": "torch",
    "stable-baselines3": "stable-baselines3",
}


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo`` (the platform's processor string elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (empty where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def package_versions() -> dict[str, str]:
    """Installed versions of the libraries that matter here (``"not installed"`` when absent)."""
    versions = {}
    for name, distribution in _PACKAGES.items():
        try:
            versions[name] = importlib.metadata.version(distribution)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def describe_machine() -> dict[str, object]:
    """Everything the report prints about the machine.

    :return: ``{"cpu", "cores", "os", "python", "packages", "load"}``
    """
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count() or 0,
        "os": f"{platform.system()} {platform.release()}",
        "python": sys.version.split()[0],
        "packages": package_versions(),
        "load": load_average(),
    }
