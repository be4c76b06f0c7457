"""The default run's share of a parametrised check: the cases named by ``keep`` run by default,
the others (more shapes of the same check) are marked ``slow`` and run under ``-m slow``."""

import pytest


def slow_except(cases, keep):
    """``cases`` (tuples of arguments) with every case whose index is not in ``keep`` marked slow."""
    return [c if i in keep else pytest.param(*c, marks=pytest.mark.slow) for i, c in enumerate(cases)]
