"""What the default run spends: its share of a parametrised check (``slow_except``), and the
compile level of the few programs that run thousands of steps (``run_heavy``)."""

import contextlib
import functools

import jax
import pytest


def slow_except(cases, keep):
    """``cases`` (tuples of arguments) with every case whose index is not in ``keep`` marked slow."""
    return [c if i in keep else pytest.param(*c, marks=pytest.mark.slow) for i, c in enumerate(cases)]


# The suite compiles at LLVM's -O0 (conftest.py): right for programs run a few times, not for a
# learning test's chunk, which runs thousands of updates. On the 2-core CPU (2026-12-25) one
# update of the tiny-maze SF-RL learning test took 39 ms at -O0 and 10 ms at -O1; its chunk
# compiled in about 26 s and 40 s; `SFJAX_TEST_JAXCACHE=off python -m pytest -n 0
# "tests/test_trainer.py::test_learns_tiny_maze_close_to_astar[sf_rl]"` took 116 s without
# run_heavy and 91 s with it (then checking from 2,560 env steps).
RUN_HEAVY_OPTIONS = {"xla_backend_optimization_level": 1, "xla_llvm_disable_expensive_passes": True}


@contextlib.contextmanager
def run_heavy():
    """The programs ``jax.jit`` makes inside this block compile with RUN_HEAVY_OPTIONS (a stage
    makes its chunk program when it is built, its tests' programs on first use). The options are
    part of the persistent cache's key."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(jax, "jit", functools.partial(jax.jit, compiler_options=RUN_HEAVY_OPTIONS))
        yield
