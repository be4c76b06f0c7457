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
"""

from __future__ import annotations

import math
import os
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


class Checkpoints:
    def __init__(self, directory: str | os.PathLike, keep: int = 2):
        import orbax.checkpoint as ocp  # 2 s to import: only runs that checkpoint pay it

        self._ocp = ocp
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False, create=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    def latest(self) -> int | None:
        return self._manager.latest_step()

    def all(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, position: int, state: Any, meta: dict) -> None:
        ocp = self._ocp
        self._manager.save(
            position,
            args=ocp.args.Composite(state=ocp.args.StandardSave(_encode(state)), meta=ocp.args.JsonSave(meta)),
            force=True,
        )
        self._manager.wait_until_finished()

    def meta(self, position: int) -> dict:
        ocp = self._ocp
        return dict(self._manager.restore(position, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])

    def restore(self, position: int, template: Any) -> Any:
        ocp = self._ocp
        target = _host_target(template)
        out = self._manager.restore(position, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
        return _decode(out["state"], template)

    def close(self) -> None:
        self._manager.close()
