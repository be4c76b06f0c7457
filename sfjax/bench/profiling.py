"""Where a jitted program's device time goes: a JAX profiler trace, summarised per kernel.

``jax.profiler.trace(dir, create_perfetto_trace=True)`` writes a Chrome-format trace
(``perfetto_trace.json.gz``) beside its xplane file; this reads it with the standard library only
(the GPU machine has no profile plugin to view xplane files) and sums the complete ("X") events
of the device's processes per event name: on a GPU those are the kernels XLA launched (fusions,
GEMMs, copies), so the top of the list says which ops of an update to work on.

    from sfjax.bench import profiling
    with profiling.trace(out_dir):
        run_the_program()
    rows = profiling.summarise(out_dir)        # [{name, total_ms, calls, share}], largest first
    print(profiling.table(rows[:25]))
"""

from __future__ import annotations

import contextlib
import glob
import gzip
import json
import os
from collections import defaultdict
from typing import Iterable

DEVICE_MARKERS = ("/device:GPU", "/device:TPU", "GPU:", "TPU:")


@contextlib.contextmanager
def trace(out_dir: str | os.PathLike):
    """``jax.profiler.trace`` that also writes the perfetto (Chrome JSON) trace ``summarise`` reads."""
    import jax

    with jax.profiler.trace(str(out_dir), create_perfetto_trace=True):
        yield


def _latest_trace(out_dir) -> str:
    found = sorted(
        glob.glob(os.path.join(str(out_dir), "**", "perfetto_trace.json.gz"), recursive=True), key=os.path.getmtime
    )
    if not found:
        raise FileNotFoundError(
            f"no perfetto_trace.json.gz under {out_dir} (was it traced with "
            "profiling.trace / create_perfetto_trace=True?)"
        )
    return found[-1]


def summarise(out_dir: str | os.PathLike, device_only: bool = True) -> list[dict]:
    """Per event name over the newest trace under ``out_dir``: total milliseconds, calls and the
    share of the summed time, largest first. ``device_only``: the device processes' events
    (kernels) when the trace has any, else every process (a CPU run)."""
    with gzip.open(_latest_trace(out_dir), "rt", encoding="utf-8") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    procs = {
        e["pid"]: e.get("args", {}).get("name", "")
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    device = {pid for pid, name in procs.items() if any(m in name for m in DEVICE_MARKERS)}
    keep = device if (device_only and device) else set(procs) | {e.get("pid") for e in events}
    total, calls = defaultdict(float), defaultdict(int)
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in keep and "dur" in e:
            total[e["name"]] += float(e["dur"])
            calls[e["name"]] += 1
    s = sum(total.values()) or 1.0
    rows = [dict(name=k, total_ms=v / 1e3, calls=calls[k], share=v / s) for k, v in total.items()]
    return sorted(rows, key=lambda r: -r["total_ms"])


def table(rows: Iterable[dict], width: int = 70) -> str:
    lines = [f"{'kernel / event':<{width}} {'ms':>10} {'calls':>7} {'share':>6}"]
    for r in rows:
        name = r["name"] if len(r["name"]) <= width else r["name"][: width - 3] + "..."
        lines.append(f"{name:<{width}} {r['total_ms']:>10.2f} {r['calls']:>7d} {100 * r['share']:>5.1f}%")
    return "\n".join(lines)
