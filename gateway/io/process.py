"""This process's resource use, for health: resident memory, CPU seconds and threads.

Memory is the current resident set from /proc/self/statm (Linux); where there is no /proc,
the peak resident set from getrusage. Nothing is sampled in the background: each call reads
the values of that instant.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ProcessStats", "process_stats"]


@dataclass(frozen=True, slots=True)
class ProcessStats:
    rss_mb: float  # resident memory, MB (10^6 bytes)
    cpu_s: float  # user + system CPU time, s
    threads: int  # Python threads alive


def process_stats() -> ProcessStats:
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        rss_mb = pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        import resource

        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3  # kB on Linux
    t = os.times()
    return ProcessStats(round(rss_mb, 1), round(t.user + t.system, 2), threading.active_count())
