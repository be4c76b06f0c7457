"""``sfjax.pose`` and ``python -m sfjax.pose`` name ``sfjax.analysis.pose`` (Fig. 7's pose analysis)."""

import sys

from sfjax.analysis import pose as _pose

if __name__ == "__main__":
    _pose.main()
else:
    sys.modules[__name__] = _pose  # the same module: its names, private ones included, and monkeypatching
