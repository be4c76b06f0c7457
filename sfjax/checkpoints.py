"""Orbax checkpoints of a run: the TrainState plus where the training loop stood (``meta``).

    ckpts = Checkpoints(run_dir / "checkpoints", keep=2)
    ckpts.save(position, ts, meta)          # synchronous; keeps the last ``keep``
    meta = ckpts.meta(ckpts.latest())       # read the loop position alone, cheaply
    ts = ckpts.restore(position, template)  # template: a TrainState of the same structure

``position`` numbers the loop's events (every chunk and every stage end), so it grows by one per
save opportunity and is the same in a resumed and an uninterrupted run. ``meta`` is JSON: stage
index, chunk, whether the stage is finished, the metrics.jsonl byte offset, the wall time, ...

The restore target is built from ``template``: ``Stage.abstract_state()`` (ShapeDtypeStructs) or a
concrete TrainState from ``Stage.init`` (structure, dtypes). Typed PRNG keys are stored as their
raw key data.

``restore`` reads every leaf into host memory and hands it to the device *uncommitted*, like the
outputs of jit and of ``Stage.init``. Why: jit keys its executables on committedness, and orbax
restores device arrays committed to a device, so a resumed run compiled its chunk program again
(twice: for the restored state, then for that call's committed outputs) -- on the GPU a second
compile also autotunes its kernels again, under whatever else shares the GPU, and can pick other
GEMM algorithms, so the resumed run's numerics drifted from an uninterrupted one's. Reading on
the host also never holds two device copies of the replay.

Faults. Every checkpoint gets a manifest (``sfjax-manifest.json``: each file's size and CRC-32,
written after orbax has finished it), and ``Checkpoints(..., verify=True)`` (a resume) checks the
newest ones against theirs before orbax opens the directory: a damaged one (a file truncated,
missing or changed, its manifest unreadable, its ``meta`` not JSON) is moved aside to
``<dir>.damaged/<position>`` -- renamed, never deleted -- and listed in ``set_aside``, so the run
goes on from the newest intact one. A checkpoint without a manifest (written before they existed)
is read as it is. A failed write (a full disk) removes its partial directory and raises
``WriteFailed`` (one line; ``sfjax.train`` exits with ``WRITE_FAILED_RC``): the checkpoints before
it are untouched, and ``resume=true`` goes on from them once there is space again.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import shutil
import threading
import time
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _is_key(x) -> bool:
    return isinstance(x, (jax.Array, jax.ShapeDtypeStruct)) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _is_empty(x) -> bool:
    return hasattr(x, "shape") and hasattr(x, "dtype") and math.prod(x.shape) == 0


# Orbax refuses zero-size arrays (an mjx.Data of a model without actuators has some): they are
# saved as this scalar and rebuilt from the template's shape and dtype.
_EMPTY = np.zeros((), np.int8)


def _encode(tree):
    """What is saved: raw key data for typed keys, a marker for zero-size arrays."""

    def one(x):
        if _is_empty(x):
            return _EMPTY
        return jax.random.key_data(x) if _is_key(x) else x

    return jax.tree.map(one, tree)


def _abstract(template):
    """The restore target of ``_encode(template)``: ShapeDtypeStructs with shardings (from a
    concrete or an abstract template)."""
    default = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def one(x):
        if _is_empty(x):
            return jax.ShapeDtypeStruct((), _EMPTY.dtype, sharding=default)
        if _is_key(x):
            x = jax.eval_shape(jax.random.key_data, x)
        if isinstance(x, (jax.Array, jax.ShapeDtypeStruct)):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None) or default)
        return x

    return jax.tree.map(one, template)


def _host_target(template):
    """The restore target of ``_encode(template)`` as numpy arrays (orbax then reads into host
    memory; ``np.empty`` reserves pages without touching them)."""

    def one(x):
        if _is_empty(x):
            return np.empty((), _EMPTY.dtype)
        if _is_key(x):
            x = jax.eval_shape(jax.random.key_data, x)
        if isinstance(x, (jax.Array, jax.ShapeDtypeStruct)):
            return np.empty(x.shape, x.dtype)
        return x

    return jax.tree.map(one, template)


def _decode(tree, template):
    """Restored leaves -> the template's kinds, on the default device, uncommitted."""

    def one(x, t):
        if _is_empty(t):
            return jnp.zeros(t.shape, t.dtype)
        if _is_key(t):
            impl = jax.random.key_impl(t) if isinstance(t, jax.Array) else t.dtype._impl
            return jax.random.wrap_key_data(jnp.asarray(x), impl=impl)
        return jnp.asarray(x) if isinstance(x, np.ndarray) else x

    return jax.tree.map(one, tree, template)


MANIFEST = "sfjax-manifest.json"
WRITE_FAILED_RC = 4  # exit status of a run whose checkpoint could not be written (a full disk)
_TMP = ".orbax-checkpoint-tmp"  # orbax writes a checkpoint under <position><_TMP>..., then renames it
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


class WriteFailed(RuntimeError):
    """A checkpoint could not be written (its partial directory is removed)."""


def disk_full(e: BaseException) -> bool:
    """Whether ``e`` says the disk (or the quota) is full: an OSError, or tensorstore's error
    (a ValueError naming the OS error code) that orbax passes on."""
    if isinstance(e, OSError) and e.errno in _DISK_FULL:
        return True
    text = str(e)
    return "No space left on device" in text or any(f"os_error_code='{n}'" in text for n in _DISK_FULL)


def _crc(path: str) -> int:
    crc = 0
    with open(path, "rb") as f:
        while block := f.read(1 << 24):
            crc = zlib.crc32(block, crc)
    return crc


def _files(step_dir: str) -> dict:
    """{relative path: [size, crc32]} of every file of a checkpoint but its manifest."""
    out = {}
    for root, _, names in os.walk(step_dir):
        for name in names:
            path = os.path.join(root, name)
            rel = os.path.relpath(path, step_dir)
            if not rel.startswith(MANIFEST):
                out[rel] = [os.path.getsize(path), _crc(path)]
    return dict(sorted(out.items()))


def write_manifest(step_dir: str) -> None:
    tmp = os.path.join(step_dir, MANIFEST + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump({"files": _files(step_dir)}, f)
    os.replace(tmp, os.path.join(step_dir, MANIFEST))


def damage(step_dir: str) -> str | None:
    """What is wrong with a checkpoint directory against its manifest (None: intact, or no
    manifest to check it by)."""
    path = os.path.join(step_dir, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            want = json.load(f)["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"its {MANIFEST} is unreadable ({type(e).__name__})"
    for rel, entry in want.items():
        full = os.path.join(step_dir, rel)
        if not os.path.isfile(full):
            return f"{rel} is missing"
        size = os.path.getsize(full)
        if size != entry[0]:
            return f"{rel} has {size} bytes, {entry[0]} were written"
        if _crc(full) != entry[1]:
            return f"{rel} differs from what was written (CRC-32)"
    return None


@contextlib.contextmanager
def _quiet_orbax():
    """Orbax logs the tracebacks of its worker threads (absl ERROR) before it raises: the caller
    reports the failure in one line instead."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _join_orbax_threads(timeout: float = 120.0) -> None:
    """Wait for the threads orbax writes a checkpoint's parts in (its ``_SignalingThread``s):
    when one part fails, orbax raises at once while the others still write."""
    end = time.monotonic() + timeout
    for t in threading.enumerate():
        if type(t).__name__ == "_SignalingThread" and t is not threading.current_thread():
            t.join(max(0.0, end - time.monotonic()))


def _steps(directory: str) -> list[int]:
    if not os.path.isdir(directory):
        return []
    return sorted(int(n) for n in os.listdir(directory) if n.isdigit() and os.path.isdir(os.path.join(directory, n)))


class Checkpoints:
    def __init__(self, directory: str | os.PathLike, keep: int = 2, verify: bool = False):
        """``verify``: check the newest checkpoints against their manifests first, and move each
        damaged one aside until the newest is intact (``set_aside``: [(position, what is wrong,
        where it went)]). Partial checkpoints (a write that never finished) are removed."""
        import orbax.checkpoint as ocp  # 2 s to import: only runs that checkpoint pay it

        self._ocp = ocp
        self.directory = os.path.abspath(directory)
        self._keep = keep
        self.set_aside: list[tuple[int, str, str]] = []
        self._remove_partial()
        if verify:
            for pos in reversed(_steps(self.directory)):
                why = damage(self._step_dir(pos))
                if why is None:
                    break
                self._set_aside(pos, why)
        self._open()
        if verify:
            while (pos := self.latest()) is not None:  # also what has no manifest: its meta must read
                try:
                    self.meta(pos)
                    break
                except Exception as e:  # noqa: BLE001 - any failure to read it is damage
                    self._manager.close()
                    self._set_aside(pos, f"its meta is unreadable ({type(e).__name__})")
                    self._open()

    def _open(self):
        ocp = self._ocp
        options = ocp.CheckpointManagerOptions(max_to_keep=self._keep, enable_async_checkpointing=False, create=True)
        with _quiet_orbax():
            self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    def _step_dir(self, position: int) -> str:
        return os.path.join(self.directory, str(position))

    def _set_aside(self, position: int, why: str) -> None:
        aside = self.directory.rstrip(os.sep) + ".damaged"
        os.makedirs(aside, exist_ok=True)
        dest, n = os.path.join(aside, str(position)), 1
        while os.path.exists(dest):
            dest, n = os.path.join(aside, f"{position}.{n}"), n + 1
        os.rename(self._step_dir(position), dest)
        self.set_aside.append((position, why, dest))

    def _remove_partial(self, position: int | None = None) -> None:
        """Remove what orbax left of a checkpoint write that never finished (of ``position``, or all)."""
        if not os.path.isdir(self.directory):
            return
        for name in os.listdir(self.directory):
            if _TMP in name and (position is None or name.split(".")[0] == str(position)):
                shutil.rmtree(os.path.join(self.directory, name), ignore_errors=True)

    def latest(self) -> int | None:
        return self._manager.latest_step()

    def all(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, position: int, state: Any, meta: dict) -> None:
        """Write checkpoint ``position`` and its manifest; WriteFailed (and nothing of it left)
        if the disk is full or the write fails in the file system."""
        ocp = self._ocp
        try:
            with _quiet_orbax():
                self._manager.save(
                    position,
                    args=ocp.args.Composite(state=ocp.args.StandardSave(_encode(state)), meta=ocp.args.JsonSave(meta)),
                    force=True,
                )
                self._manager.wait_until_finished()
            write_manifest(self._step_dir(position))
        except Exception as e:
            if not (isinstance(e, OSError) or disk_full(e)):
                raise
            with _quiet_orbax(), contextlib.suppress(Exception):
                self._manager.wait_until_finished()
                _join_orbax_threads()  # its other parts' writes may still run: let them end first
            self._remove_partial(position)  # (one orbax finished stays: it is whole, without a manifest)
            why = "no space left on device" if disk_full(e) else f"{type(e).__name__}: {e}"
            raise WriteFailed(f"checkpoint {position} of {self.directory} could not be written: {why}") from None

    def meta(self, position: int) -> dict:
        ocp = self._ocp
        with _quiet_orbax():
            return dict(self._manager.restore(position, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])

    def restore(self, position: int, template: Any) -> Any:
        ocp = self._ocp
        target = _host_target(template)
        with _quiet_orbax():
            out = self._manager.restore(position, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
        return _decode(out["state"], template)

    def close(self) -> None:
        with _quiet_orbax():
            self._manager.close()
        self._remove_partial()
