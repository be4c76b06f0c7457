"""``python -m sfjax.bench env|train|eval ...``: see ``sfjax.bench.cli``."""

from sfjax.bench.cli import main

main()
