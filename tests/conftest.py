import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# The suite is bound by XLA:CPU compiles, and many tests (and the `python -m sfjax.train`
# subprocesses of test_cli, which inherit this environment) compile the same tiny programs again.
# JAX's persistent compilation cache, one directory per pytest run shared by its xdist workers,
# lets every later compile of an identical program load the first one's executable. Only
# programs that took >= 0.5 s to compile are written (cheap ones cost more to store than to
# rebuild). A fresh directory per run keeps the run's timings honest and stale files out;
# SFJAX_TEST_JAXCACHE=DIR names a directory to keep across runs instead, SFJAX_TEST_JAXCACHE=off
# turns the cache off.
_RUN = os.environ.setdefault("SFJAX_TEST_RUN", str(os.getpid()))  # xdist workers inherit the controller's
_OWN_CACHE = "SFJAX_TEST_JAXCACHE" not in os.environ
_CACHE = os.environ.get("SFJAX_TEST_JAXCACHE") or os.path.join(tempfile.gettempdir(), f"sfjax-test-jaxcache-{_RUN}")
if _CACHE != "off":
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
else:  # also keeps run.compile_cache=auto of the runs the tests make from opening one
    os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"

# XLA:CPU at LLVM's -O0, without its expensive passes: the suite's programs are tiny, so compiling
# them dominates and running them does not. On the 2-core CPU (2026-12-25), `SFJAX_TEST_JAXCACHE=off
# python -m pytest -n 0 tests/test_trainer.py::test_evaluate_old_task_with_its_head
# "tests/test_trainer.py::test_learns_tiny_maze_close_to_astar[dqn]"` took 212 s at the default level,
# 110 s with these flags (set XLA_FLAGS=--xla_backend_optimization_level=2 to compare). XLA_FLAGS
# given by the caller are kept.
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE}".strip()

import chex
import pytest


@pytest.fixture(autouse=True)
def _fresh_trace_counts():
    """chex.assert_max_traces counts per function name across tests; start every test at zero."""
    chex.clear_trace_counter()
    yield


def pytest_sessionfinish(session):
    """The controller (not an xdist worker) removes the run's own cache directory at the end."""
    if _OWN_CACHE and "PYTEST_XDIST_WORKER" not in os.environ:
        shutil.rmtree(_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """The learning tests (the run's longest single tests) first, the rest in their order (a stable
    sort): --dist loadgroup hands tests out in this order, keeping two queued on each worker, after
    the xdist_groups (largest first), so the long ones start at once and no worker is left to end
    the run alone with one of them."""
    items.sort(key=lambda item: 0 if item.get_closest_marker("learning") else 1)
