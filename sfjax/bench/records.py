"""The benchmark records of docs/results/bench.json, and how they are timed.

Each record is ``{"value", "unit", "device", "jax", "n", "maze", "command", "date"}`` (and any
extra keys) under a benchmark name. Timings: compile and one warm-up call first, then the median
of ``reps`` timed calls, each ended by ``block_until_ready``.
"""

from __future__ import annotations

import datetime
import time

import jax
import numpy as np


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)}"


def timeit(fn, *args, reps: int = 5) -> float:
    """Median seconds of ``fn(*args)`` after a compile + warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def record(name, value, unit, n, maze, command, **extra):
    rec = dict(
        value=float(value),
        unit=unit,
        device=device_name(),
        jax=jax.__version__,
        n=int(n),
        maze=maze,
        command=command,
        date=datetime.date.today().isoformat(),
    )
    rec.update(extra)
    return name, rec
