"""sfjax.analysis.surrogate: the refit of SF-RL heads on a DQN run's frozen features (CPU, a tiny maze)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfjax
from sfjax.agent import trainer
from sfjax.agent.config import AgentConfig, RunConfig
from sfjax.mazes import parse
from sfjax.analysis import surrogate as bm

pytestmark = pytest.mark.slow  # trains DQN and refits SF heads: a diagnostic tool's check

TINY = """#####
#...#
#.#.#
#..G#
#####"""
DQN = AgentConfig(
    kind="dqn",
    lr=1e-3,
    batch_size=8,
    target_update_every=5,
    update_every=4,
    learning_starts=32,
    replay_capacity=256,
    eps_decay_steps=100,
    max_tasks=1,
)
RUN = RunConfig(num_envs=4, chunk_steps=64, num_seeds=2, eval_steps=96, eval_envs=4, final_test_episodes=8)


@pytest.fixture(scope="module")
def trained():
    env = sfjax.make_env(parse(TINY, name="tiny3x3"), image_size=16, obs="rgb", step_limit=20)
    stage = trainer.make_stage(DQN, bm.NET, RUN, env, 0)
    stage.keep_next_frames = True  # as run_variant sets it for an sf refit
    ts = stage.init(jax.random.PRNGKey(0))
    for _ in range(4):  # 256 env steps: the replay full, some updates, some goal arrivals
        ts, _ = stage.run_chunk(ts)
    return env, stage, ts


def test_sf_heads_on_dqn_phi_read_dqns_features_and_fit(trained):
    env, stage, ts = trained
    model, params, losses = bm.sf_on_dqn_phi(stage, ts, updates=1200, net=bm.NET, goal=2)
    obs = ts.env_state.obs[0]  # seed 0's current stacks [E, H, W, C]
    p0 = jax.tree_util.tree_map(lambda x: x[0], params)
    d0 = jax.tree_util.tree_map(lambda x: x[0], ts.params)
    # the SF model's φ is DQN's own (its encoder, ReLU included): DQN's head on it gives DQN's Q
    phi = model.apply({"params": p0}, obs, method=model.phi)
    np.testing.assert_allclose(
        phi @ d0["q"]["kernel"] + d0["q"]["bias"], stage.model.apply({"params": d0}, obs), rtol=1e-5, atol=1e-5
    )
    assert bool(jnp.all(phi >= 0))
    # θ_φ stayed frozen; ψ and ω moved from their new initialisation, and their loss fell
    for a, b in zip(jax.tree_util.tree_leaves(params["phi"]), jax.tree_util.tree_leaves(ts.params["phi"])):
        np.testing.assert_array_equal(a, b)
    init = model.init(jax.random.PRNGKey(11), obs[:1])["params"]
    assert not np.allclose(p0["omega"]["w"], init["omega"]["w"])
    for part in ("sf_td", "reward"):
        assert len(losses[part]["first"]) == RUN.num_seeds
        assert np.all(np.isfinite(losses[part]["first"] + losses[part]["last"])), losses
    # ω is a regression on fixed features: its loss falls (Eq. 6's may grow with ψ's scale)
    assert all(l < f for f, l in zip(losses["reward"]["first"], losses["reward"]["last"])), losses
    # its greedy test runs from the stage's test starts, one summary per seed
    rows = bm.greedy_final_test(model, params, env, RUN)
    assert len(rows) == RUN.num_seeds
    assert all(0 <= r["successes"] <= RUN.final_test_episodes == r["episodes"] for r in rows)
