"""The TrainState's size against the device's memory, checked when a stage is built."""

from __future__ import annotations

import logging

import numpy as np

from sfjax.agent.stage import AbstractState
from sfjax.cli.compose import ConfigError

log = logging.getLogger("sfjax.train")


def device_memory_limit() -> int | None:
    """Bytes the first device's allocator may use (XLA_PYTHON_CLIENT_MEM_FRACTION applied), or None
    where the backend does not say (CPU)."""
    import jax

    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # backends without memory stats
        return None
    limit = stats.get("bytes_limit")
    return int(limit) if limit else None


def _nbytes(tree) -> int:
    import jax
    import numpy as np

    leaves = jax.tree_util.tree_leaves(tree)
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in leaves if hasattr(x, "dtype"))


def check_state_memory(stage, k: int, setup) -> None:
    """Log the size of stage k's TrainState (all seeds) and refuse, before any compile, one that
    cannot fit the device: the replay and next-frame rings are most of it (num_seeds x task slots
    x replay_capacity frames each)."""
    if not isinstance(stage, AbstractState):
        return
    try:
        tree = stage.abstract_state()
    except Exception as e:  # a stage that cannot describe its state: nothing to check
        log.debug("stage %d: no abstract state (%s)", k, e)
        return
    # members sharded over sweep.devices devices (the trainer's mesh): each holds its share
    share = max(1, len(getattr(getattr(stage, "mesh", None), "devices", np.zeros(1)).flat))
    total = _nbytes(tree) // share
    frames = _nbytes([getattr(tree, "replay", None), getattr(tree, "next_frames", None)]) // share
    limit = device_memory_limit()
    gb = lambda b: f"{b / 1e9:.3g} GB"
    log.info(
        "stage %d: TrainState %s for %d member(s) per device, of which replay and next frames %s%s",
        k,
        gb(total),
        len(setup.members or range(setup.run.num_seeds)) // share,
        gb(frames),
        f"; the device allows {gb(limit)}" if limit else "",
    )
    if limit and total > limit:
        raise ConfigError(
            f"stage {k} ({setup.maps[k]}): the TrainState needs {gb(total)} "
            f"({gb(frames)} of replay and next frames) but the device allows {gb(limit)}; "
            f"lower run.num_seeds={setup.run.num_seeds} or agent.replay_capacity={setup.agent.replay_capacity}, "
            f"store depth as agent.replay_float_dtype=float16 (now {setup.agent.replay_float_dtype}), "
            "or raise XLA_PYTHON_CLIENT_MEM_FRACTION"
        )
