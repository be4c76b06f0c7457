"""sfjax: successor-feature RL for navigation across similar environments, in JAX on MuJoCo MJX.

env = sfjax.make_env("map3")        # see sfjax.mazes
"""

from sfjax.mazes import load, make_env, registered

__all__ = ["load", "make_env", "registered"]
__version__ = "0.1.0"
