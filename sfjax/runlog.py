"""The log of one run: ``metrics.jsonl`` (the source of truth), TensorBoard events, optional Weights &
Biases logging, a progress bar.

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
import secrets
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
    """Appends rows to metrics.jsonl and mirrors their numbers to TensorBoard and, where asked, to
    Weights & Biases (``wandb``: the keyword arguments of ``start_wandb``); ``media`` logs a
    stage's trajectory plot and rollout video to both."""

    def __init__(
        self,
        run_dir: str | os.PathLike,
        tensorboard: bool = True,
        purge_step: int | None = None,
        wandb: Mapping[str, Any] | None = None,
    ):
        self.path = os.path.join(run_dir, METRICS)
        self._f = open(self.path, "a", encoding="utf-8")
        self._tb = None
        self._wandb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:  # optional: metrics.jsonl is the record
                print("sfjax: tensorboardX is not installed; no TensorBoard events", file=sys.stderr)
            else:
                self._tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=purge_step, flush_secs=30)
        if wandb is not None:
            self._wandb = start_wandb(run_dir, **wandb)

    def write(self, row: Mapping[str, Any]) -> dict:
        row = to_jsonable(dict(row))
        self._f.write(json.dumps(row, allow_nan=False) + "\n")
        self._f.flush()
        if self._tb is not None or self._wandb is not None:
            values = scalars(row)
            step = int(row.get("total_env_steps") or 0)
            if self._tb is not None:
                for tag, v in values.items():
                    self._tb.add_scalar(tag, v, step)
            if self._wandb is not None and values:
                self._wandb.log(values, step=step)
        return row

    def media(self, tag: str, step: int, plot: str | None = None, video: str | None = None, frames=None) -> None:
        """A trajectory plot (a PNG path) and a rollout video (its path; ``frames``, uint8 [N, h, w, 3],
        for TensorBoard) under ``tag``. TensorBoard: the plot as an image, the video as an animated
        GIF image (what tensorboardX's add_video writes, encoded here with imageio: add_video itself
        needs moviepy) and the video's path as text; W&B: ``wandb.Image`` and ``wandb.Video`` of
        the files."""
        if self._tb is not None:
            if plot is not None:
                import imageio.v3 as iio

                self._tb.add_image(f"{tag}/trajectories", iio.imread(plot)[..., :3], step, dataformats="HWC")
            if video is not None:
                self._tb.add_text(f"{tag}/video_path", video, step)
            if frames is not None:
                self._tb_gif(f"{tag}/rollout", frames, step)
        if self._wandb is not None:
            import wandb

            logged = {}
            if plot is not None:
                logged[f"{tag}/trajectories"] = wandb.Image(plot)
            if video is not None:
                logged[f"{tag}/rollout"] = wandb.Video(video, format=os.path.splitext(video)[1][1:])
            if logged:
                self._wandb.log(logged, step=step)

    def _tb_gif(self, tag: str, frames, step: int) -> None:
        from tensorboardX.proto.summary_pb2 import Summary

        from sfjax import media

        frames = np.asarray(frames)
        image = Summary.Image(
            height=frames.shape[1], width=frames.shape[2], colorspace=3, encoded_image_string=media.gif_bytes(frames)
        )
        self._tb._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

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
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None
        if not self._f.closed:
            self._f.close()


def scalars(row: Mapping[str, Any]) -> dict:
    """{tag: number} of a row as TensorBoard and W&B get it: ``train/<key>``, ``eval/<map>/<key>``,
    ``test/<map>/<key>``, ``astar/<map>/<key>``; the mean where a value is one per vmapped seed;
    rows of other events give {}."""
    event = row.get("event")
    where = {
        "train": "train",
        "eval": f"eval/{row.get('task_map')}",
        "final_test": f"test/{row.get('test_map')}",
        "astar": f"astar/{row.get('test_map')}",
    }.get(event)
    out = {}
    if where is None:
        return out
    for k, v in row.items():
        if k in ROW_KEYS:
            continue
        if isinstance(v, list):  # one value per vmapped seed: log the mean
            v = [x for x in v if isinstance(x, (int, float)) and not isinstance(x, bool)]
            v = float(np.mean(v)) if v else None
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[f"{where}/{k}"] = v
    if event == "train" and row.get("steps_per_sec") is not None:
        out["train/steps_per_sec"] = row["steps_per_sec"]
    return out


WANDB_ID = "wandb_id.txt"


def start_wandb(
    run_dir, project: str = "sfjax", entity: str | None = None, mode: str = "online", name=None, config=None
):
    """``wandb.init`` of a run directory: its files under RUN_DIR/wandb, the run's id kept in
    RUN_DIR/wandb_id.txt so that a resumed run logs into the same W&B run (``resume="allow"``).
    ``mode``: online, offline (``wandb sync RUN_DIR/wandb/offline-run-*`` uploads it later) or
    disabled; the WANDB_MODE environment variable, where set, wins."""
    try:
        import wandb
    except ImportError:
        raise RuntimeError("log.wandb=true needs the wandb package: pip install 'sfjax[wandb]'") from None
    id_path = os.path.join(run_dir, WANDB_ID)
    if os.path.exists(id_path):
        with open(id_path, encoding="utf-8") as f:
            run_id = f.read().strip()
    else:
        run_id = secrets.token_hex(4)  # W&B ids: lower-case letters and digits
        with open(id_path, "w", encoding="utf-8") as f:
            f.write(run_id + "\n")
    return wandb.init(
        project=project,
        entity=entity,
        mode=os.environ.get("WANDB_MODE", mode),
        dir=os.fspath(run_dir),
        id=run_id,
        name=name,
        config=config,
        resume="allow",
    )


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
