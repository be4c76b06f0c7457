"""sfjax.analysis.q_table: the true model's V* and Q* obey Bellman's equation and the episode
reward; the per-pose table of a network with known values (a fake SF model: constant R̂, a
constant Q) gives exactly the shares, the false goals, the stand fixed point and the split of
Q's error along greedy rollouts that the definitions give; a bad run dir is refused."""

import jax.numpy as jnp
import numpy as np
import pytest

import sfjax
from sfjax.mazes import astar, parse

from sfjax.analysis import q_table as qd

LAYOUT = """#######
#SS...#
#S.##.#
#..#G.#
#######"""
GAMMA = 0.9


@pytest.fixture(scope="module")
def lay():
    return parse(LAYOUT, name="q_diagnose_test")


def test_true_values_obey_bellman_and_the_episode_reward(lay):
    v, q = qd.true_values(lay, GAMMA, -0.04, 1.0, -0.96)
    n = astar.bfs_cost_to_go(lay)
    free = (n < astar.UNREACHABLE) & (n > 0)
    assert free.sum() > 20
    np.testing.assert_allclose(q.max(-1)[free], v[free], atol=1e-12)  # V* = max_a Q*
    # n steps to the goal: the undiscounted limit is astar.episode_reward(n)
    v1, _ = qd.true_values(lay, 1.0 - 1e-12, -0.04, 1.0, -0.96)
    np.testing.assert_allclose(v1[free], astar.episode_reward(n[free]), atol=1e-6)
    # a forward move into a wall costs the step and the collision, and keeps the state
    r, c = 1, 1  # top-left start, facing north (h = 1) into the outer wall
    np.testing.assert_allclose(q[r, c, 1, astar.FORWARD], -1.0 + GAMMA * v[r, c, 1])
    np.testing.assert_allclose(q[r, c, 1, astar.STAND], -0.04 + GAMMA * v[r, c, 1])


class _FakeSF:
    """What PoseDiagnosis calls of an SFNetwork: φ, R̂ = φᵀω (here params['r'] everywhere) and
    Q(s, ·) (here params['q'] everywhere), through flax's apply(variables, *args, method=...)."""

    def apply(self, variables, *args, method):
        return method(variables["params"], *args)

    def phi(self, params, obs):
        return jnp.ones((obs.shape[0], 1))

    def reward(self, params, phi):
        return jnp.full((phi.shape[0],), params["r"])

    def q(self, params, obs, head):
        return jnp.broadcast_to(params["q"], (obs.shape[0], 4))


@pytest.mark.slow  # greedy rollouts from every lattice pose: a diagnostic tool's check
def test_a_network_of_known_values_gives_the_defined_table(lay):
    env = sfjax.make_env(lay, image_size=8, obs="gray", step_limit=50)
    horizon = 3
    table = qd.PoseDiagnosis(env, _FakeSF(), GAMMA, horizon=horizon)
    v, _ = qd.true_values(lay, GAMMA, -0.04, 1.0, -0.96)
    n = astar.bfs_cost_to_go(lay)
    want_v = v[(n < astar.UNREACHABLE) & (n > 0)]
    assert table.meta["poses"] == len(want_v)
    np.testing.assert_allclose(table.meta["v_star_mean"], want_v.mean(), atol=1e-3)
    stand_first = jnp.array([1.0, 0.0, -1.0, -2.0])  # greedy: stand, everywhere
    disc = sum(GAMMA**t for t in range(horizon))

    out = table({"r": jnp.float32(0.5), "q": stand_first})
    assert out["greedy_share"] == [1.0, 0.0, 0.0, 0.0]
    assert out["false_goal_share"] == 1.0 and out["stand_greedy_false_goal_share"] == 1.0  # 0.5 > (1-γ)V* anywhere
    assert out["q_stand_fixed_point_rms"] == pytest.approx(abs(1.0 - 0.5 / (1 - GAMMA)), abs=1e-3)
    # standing never arrives: G = -0.04 Σγᵗ, Ĝ = 0.5 Σγᵗ, Q0 = 1
    assert out["rollout_reached"] == 0.0
    assert out["rollout_return_mean"] == pytest.approx(-0.04 * disc, abs=1e-3)
    assert out["psi_error_mean"] == pytest.approx(1.0 - 0.5 * disc, abs=1e-3)
    assert out["reward_model_error_mean"] == pytest.approx((0.5 + 0.04) * disc, abs=1e-3)
    assert out["q_error_mean"] == pytest.approx(1.0 + 0.04 * disc, abs=1e-3)
    assert out["regret"] > 0 and out["greedy_optimal"] == 0.0  # standing is never optimal off the goal
    # per band of steps to the goal: every pose counted once, Q = 1 against that band's V*
    bands = out["by_steps_to_goal"]
    assert sum(b["poses"] for b in bands.values()) == len(want_v)
    steps = n[(n < astar.UNREACHABLE) & (n > 0)]
    assert bands["1-1"]["poses"] == int((steps == 1).sum()) > 0
    assert bands["1-1"]["v_star_mean"] == pytest.approx(1.0, abs=1e-3)  # one step: the +1 itself
    assert all(b["q_max_mean"] == 1.0 and b["greedy_optimal"] == 0.0 for b in bands.values())
    assert out["phi_probe_r2"]["v_star"] <= 0.0  # a constant φ holds no value

    out = table({"r": jnp.float32(-0.04), "q": stand_first})
    assert out["false_goal_share"] == 0.0  # -0.04 < (1-γ)V* wherever the goal is reachable
    assert out["reward_model_error_mean"] == pytest.approx(0.0, abs=1e-4)


def test_value_probe_scores_held_out_cells():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(40), 4)  # 40 cells x 4 headings
    y = rng.normal(size=groups.size)
    informative = np.c_[y + 0.01 * rng.normal(size=y.size), rng.normal(size=(y.size, 5))]
    assert qd.value_probe(informative, y, groups) > 0.95
    assert qd.value_probe(rng.normal(size=(y.size, 6)), y, groups) < 0.2  # features that know nothing
    assert qd.value_probe(np.ones((y.size, 1)), y, groups) <= 0.0  # the constant: the train half's mean


def test_a_bad_run_dir_is_refused(tmp_path, capsys):
    assert qd.main([str(tmp_path / "none")]) == 2
    assert "no such run directory" in capsys.readouterr().err
