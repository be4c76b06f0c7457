import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import chex
import pytest


@pytest.fixture(autouse=True)
def _fresh_trace_counts():
    """chex.assert_max_traces counts per function name across tests; start every test at zero."""
    chex.clear_trace_counter()
    yield
