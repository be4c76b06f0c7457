"""sfjax: successor-feature RL for navigation across similar environments, in JAX on MuJoCo MJX.

env = sfjax.make_env("map3")        # see sfjax.mazes
pol = sfjax.load_policy(run_dir)    # a trained policy, see sfjax.policy
res = sfjax.evaluate(run_dir)       # its 50-start test, video and trajectory plot, see sfjax.eval
"""

from sfjax.mazes import load, make_env, registered
from sfjax.policy import load_policy

__all__ = ["evaluate", "load", "load_policy", "make_env", "registered"]
__version__ = "0.1.0"


def __getattr__(name):
    # sfjax.eval is imported on first use: imported here, `python -m sfjax.eval` would warn that the
    # module it runs was already imported
    if name == "evaluate":
        from sfjax.eval import evaluate

        return evaluate
    raise AttributeError(f"module 'sfjax' has no attribute {name!r}")
