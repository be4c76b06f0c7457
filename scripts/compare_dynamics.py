"""Does an env override change the robot's dynamics? Same keys, same random actions, two envs.

    python scripts/compare_dynamics.py contact_condim=1            # vs the defaults, Map3
    python scripts/compare_dynamics.py max_contacts=4 --base max_contacts=0 --maze map1

Rolls ``--envs`` auto-resetting envs for ``--steps`` random actions in the default env (plus
``--base`` overrides) and in the one with the given overrides, and prints collision counts, how
many env-steps' collision flags differ, the largest pose difference and the fraction of
env-steps whose position differs by more than 1 mm. (tests/test_env.py's max_contacts test is
the same comparison, asserted.)
"""

import argparse

import jax
import numpy as np

import sfjax
from sfjax.bench import _literal
from sfjax.mazes import wrappers


def rollout(env, n: int, steps: int, seed: int):
    venv = wrappers.batched(env)

    @jax.jit
    def roll(key):
        s = venv.reset(jax.random.split(key, n))

        def body(s, k):
            s = venv.step(s, jax.random.randint(k, (n,), 0, env.num_actions))
            return s, (s.info["pose"], s.info["collided"], s.reward)

        return jax.lax.scan(body, s, jax.random.split(key, steps))[1]

    return jax.device_get(roll(jax.random.PRNGKey(seed)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="+", metavar="KEY=VALUE")
    p.add_argument("--base", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--maze", default="map3")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=3)
    args = p.parse_args(argv)
    parse = lambda kvs: {k: _literal(v) for k, v in (kv.split("=", 1) for kv in kvs)}
    base = {"image_size": 8, **parse(args.base)}  # the camera does not move the robot
    (p0, c0, r0), (p1, c1, r1) = (
        rollout(sfjax.make_env(args.maze, **kw), args.envs, args.steps, args.seed)
        for kw in (base, {**base, **parse(args.overrides)})
    )
    d = np.abs(p1 - p0)
    print(
        f"collisions {int(c0.sum())} vs {int(c1.sum())}; env-steps whose collision flag differs: "
        f"{int((c0 != c1).sum())} of {c0.size}"
    )
    print(
        f"max |d pose|: xy {d[..., :2].max():.6f} m, yaw {d[..., 2].max():.6f} rad; "
        f"env-steps more than 1 mm apart: {(d[..., :2].max(-1) > 1e-3).mean():.1%}; "
        f"max |d reward| {np.abs(r1 - r0).max():.4f}"
    )


if __name__ == "__main__":
    main()
