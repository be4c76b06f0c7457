"""``mujoco.mjx`` imported once, without the two lines its optional Warp backend prints to stdout
where the ``warp`` package is not installed (``mujoco/mjx/warp/__init__.py``: ``print('Failed to
import warp:', e)`` and the same for ``mujoco_warp``). sfjax runs MJX's JAX backend only, so those
lines say nothing; anything else printed during the import (another reason Warp failed, say) is
passed on to stdout. ``sfjax.mazes`` imports this first, so every module under it that imports
``mujoco.mjx`` finds it imported."""

from __future__ import annotations

import contextlib
import importlib
import io
import sys

# exactly the lines of a missing optional ``warp`` package
NOTICES = (
    "Failed to import warp: No module named 'warp'",
    "Failed to import mujoco_warp: No module named 'warp'",
)


def quiet_import(name: str, drop=NOTICES):
    """``importlib.import_module(name)`` with the lines in ``drop`` left out of what the import
    prints to stdout (every other line is printed); the module. An imported module is returned
    as it is."""
    if name in sys.modules:
        return sys.modules[name]
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            return importlib.import_module(name)
    finally:
        kept = [line for line in out.getvalue().splitlines(keepends=True) if line.rstrip("\n") not in drop]
        if kept:
            sys.stdout.write("".join(kept))


quiet_import("mujoco.mjx")
