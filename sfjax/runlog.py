"""The log of one run: ``metrics.jsonl`` (the source of truth), TensorBoard events, a progress bar.

Every log event is one JSON object on one line of ``<run dir>/metrics.jsonl``::

    {"event": "train", "stage": 0, "map": "map1", "chunk": 3, "env_steps": 8000,
     "total_env_steps": 8000, "updates": 500, "wall_time": 41.2, "time": 1.7e9,
     "steps_per_sec": 190.0, "loss": 0.12, ...}                     # one per chunk, + run_chunk's m
    {"event": "eval", ..., "task": 0, "task_map": "map1", "reward_mean": ..., ...}   # per task
    {"event": "astar" | "final_test", ..., "test_map", "pretrain_map", "transfer_map",
     "method", "seed", "successes", "episodes", "reward_mean", "reward_std", "steps_mean", ...}

``env_steps`` counts the current stage's env steps (the x axis of the paper's Fig. 4);
``total_env_steps`` counts all stages (the TensorBoard step). ``TIMING_KEYS`` are the only values
that differ between a resumed run and an uninterrupted one. Non-finite floats are written as null.

A resumed run truncates the file to the byte offset its checkpoint recorded; the rows after it
(which the resumed run writes again, identically) are first moved to ``metrics.orphaned-N.jsonl``,
so nothing once written is lost and ``metrics.jsonl`` has no duplicates.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Any, Iterable, Mapping

import numpy as np

METRICS = "metrics.jsonl"
TIMING_KEYS = ("time", "wall_time", "steps_per_sec", "seconds")
# Keys that describe a row rather than measure something (not sent to TensorBoard).
ROW_KEYS = (
    "event",
    "stage",
    "map",
    "chunk",
    "env_steps",
    "total_env_steps",
    "updates",
    "task",
    "task_map",
    "test_map",
    "pretrain_map",
    "transfer_map",
    "method",
    "seed",
    "eval_group",
) + TIMING_KEYS


def to_jsonable(x: Any) -> Any:
    """Python scalars / lists from numpy and jax values; NaN and inf become None (strict JSON)."""
    if isinstance(x, Mapping):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if x is None or isinstance(x, (bool, str)):
        return x
    if hasattr(x, "shape") and hasattr(x, "dtype"):  # numpy or jax array / scalar
        a = np.asarray(x)
        if a.ndim:
            return [to_jsonable(v) for v in a.tolist()]
        x = a.item()
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, np.floating):
        return to_jsonable(float(x))
    return x


def read_rows(path: str | os.PathLike) -> list[dict]:
    """Every row of a metrics.jsonl (a torn last line, from a killed process, is skipped)."""
    rows = []
    if not os.path.exists(path):
        return rows
    with open(path, encoding="utf-8") as f:
        lines = [line.strip() for line in f]
    while lines and not lines[-1]:
        lines.pop()
    for i, line in enumerate(lines):
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i < len(lines) - 1:  # not the last line: real corruption
                raise
    return rows


def strip_timing(rows: Iterable[dict]) -> list[dict]:
    """Rows without ``TIMING_KEYS``: what must be identical between a resumed and a straight run."""
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def truncate(path: str | os.PathLike, nbytes: int) -> str | None:
    """Cut ``path`` to ``nbytes``; the cut rows go to ``metrics.orphaned-N.jsonl`` (returned)."""
    size = os.path.getsize(path) if os.path.exists(path) else 0
    if size < nbytes:
        raise RuntimeError(
            f"{path} has {size} bytes but its checkpoint recorded {nbytes}: the log was cut or "
            "replaced after the checkpoint; refusing to resume over it"
        )
    if size == nbytes:
        return None
    d = os.path.dirname(os.path.abspath(path))
    n = 1
    while os.path.exists(os.path.join(d, f"metrics.orphaned-{n}.jsonl")):
        n += 1
    orphan = os.path.join(d, f"metrics.orphaned-{n}.jsonl")
    with open(path, "rb") as f:
        f.seek(nbytes)
        tail = f.read()
    with open(orphan, "wb") as f:
        f.write(tail)
        f.flush()
        os.fsync(f.fileno())
    with open(path, "r+b") as f:
        f.truncate(nbytes)
    return orphan


class RunLog:
    """Appends rows to metrics.jsonl and mirrors their numbers to TensorBoard."""

    def __init__(self, run_dir: str | os.PathLike, tensorboard: bool = True, purge_step: int | None = None):
        self.path = os.path.join(run_dir, METRICS)
        self._f = open(self.path, "a", encoding="utf-8")
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:  # optional: metrics.jsonl is the record
                print("sfjax: tensorboardX is not installed; no TensorBoard events", file=sys.stderr)
            else:
                self._tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=purge_step, flush_secs=30)

    def write(self, row: Mapping[str, Any]) -> dict:
        row = to_jsonable(dict(row))
        self._f.write(json.dumps(row, allow_nan=False) + "\n")
        self._f.flush()
        if self._tb is not None:
            self._scalars(row)
        return row

    def _scalars(self, row: dict) -> None:
        event, step = row.get("event"), int(row.get("total_env_steps") or 0)
        where = {
            "train": "train",
            "eval": f"eval/{row.get('task_map')}",
            "final_test": f"test/{row.get('test_map')}",
            "astar": f"astar/{row.get('test_map')}",
        }.get(event)
        if where is None:
            return
        for k, v in row.items():
            if k in ROW_KEYS:
                continue
            if isinstance(v, list):  # one value per vmapped seed: log the mean
                v = [x for x in v if isinstance(x, (int, float)) and not isinstance(x, bool)]
                v = float(np.mean(v)) if v else None
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                self._tb.add_scalar(f"{where}/{k}", v, step)
        if event == "train" and row.get("steps_per_sec") is not None:
            self._tb.add_scalar("train/steps_per_sec", row["steps_per_sec"], step)

    def tell(self) -> int:
        """Bytes written so far (the resume offset a checkpoint records)."""
        self._f.flush()
        return self._f.tell()

    def sync(self) -> None:
        """Make the rows durable before a checkpoint refers to them."""
        self._f.flush()
        os.fsync(self._f.fileno())
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if not self._f.closed:
            self._f.close()


class Progress:
    """A tqdm bar over the env steps of all stages (steps/s and ETA), or nothing when disabled.
    While the bar is shown, the root logger's console handlers write through ``tqdm.write``
    (``tqdm.contrib.logging.logging_redirect_tqdm``), so a log line goes above the bar instead of
    through it; ``close`` gives the handlers back."""

    def __init__(self, total: int, initial: int = 0, enabled: bool = True):
        self._bar = self._redirect = None
        if not enabled:
            return
        try:
            from tqdm.auto import tqdm
            from tqdm.contrib.logging import logging_redirect_tqdm
        except ImportError:
            print("sfjax: tqdm is not installed; no progress bar", file=sys.stderr)
            return
        self._bar = tqdm(
            total=total,
            initial=initial,
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
            smoothing=0.1,
            file=sys.stderr,
        )
        self._redirect = logging_redirect_tqdm(tqdm_class=tqdm)
        self._redirect.__enter__()

    def update(self, n: int, desc: str | None = None, **postfix) -> None:
        if self._bar is None:
            return
        if desc is not None:
            self._bar.set_description(desc, refresh=False)
        if postfix:
            self._bar.set_postfix(
                {k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in postfix.items()}, refresh=False
            )
        self._bar.update(n)

    def write(self, msg: str) -> None:
        if self._bar is not None:
            self._bar.write(msg, file=sys.stderr)

    def close(self) -> None:
        if self._redirect is not None:
            self._redirect.__exit__(None, None, None)
            self._redirect = None
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class Clock:
    """Wall time of a run across resumes: the checkpointed seconds plus this process's."""

    def __init__(self, offset: float = 0.0):
        self.offset, self.t0 = float(offset), time.monotonic()

    def __call__(self) -> float:
        return self.offset + time.monotonic() - self.t0
