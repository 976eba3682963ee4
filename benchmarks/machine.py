"""What the benchmarks print about the machine they ran on."""

from __future__ import annotations

import platform

CPUINFO_PATH = "/proc/cpuinfo"


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (falls back to ``platform.processor()``)."""
    try:
        with open(CPUINFO_PATH, encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
