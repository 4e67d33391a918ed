"""The machine line every benchmark prints first: cores, Python, load, and a speed index.

The speed index is the best of five runs of one fixed pure-Python loop (10⁵ additions).
The load average cannot show a virtual machine's host being busy; this can.  The
same code can measure twice as slow on a slow hour of the same VM, so the speed index
lets a reader compare figures at equal speed (docs/benchmarks.md).
"""

from __future__ import annotations

import math
import os
import sys
import time
import timeit
from collections.abc import Callable

LOOP = "s = 0\nfor i in range(100_000):\n    s += i"


def speed_ms() -> float:
    """Milliseconds of the fixed loop, best of five (lower is a faster machine)."""
    return min(timeit.repeat(LOOP, number=1, repeat=5)) * 1e3


def describe() -> str:
    """``machine: …`` with cores, Python version, 1-minute load and the speed index."""
    return (
        f"machine: {os.cpu_count()} cores, python {sys.version.split()[0]}, "
        f"load {os.getloadavg()[0]:.2f}, speed index {speed_ms():.2f} ms "
        "(a 10^5-step Python loop; lower is faster)"
    )


def per_call_us(fn: Callable[[int], object], n: int, repeat: int = 5) -> float:
    """Best of ``repeat`` runs of ``fn(i)`` for i in range(n), in µs per call."""
    best = math.inf
    for _ in range(repeat):
        start = time.perf_counter_ns()
        for i in range(n):
            fn(i)
        best = min(best, (time.perf_counter_ns() - start) / n / 1000)
    return best
