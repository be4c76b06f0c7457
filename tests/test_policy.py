"""Policy exports (sfjax.policy): written from a TrainState's params and memory, loaded without the
replay, acting as the trainer's test does. No env and no training: tiny networks' parameters."""

from __future__ import annotations

import json
import os
import re
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfjax
from sfjax import policy as policy_lib
from sfjax.agent import tasks, trainer
from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig

NET = NetworkConfig(
    conv_features=(8, 8, 8),
    conv_kernels=(4, 3, 3),
    conv_strides=(2, 2, 1),
    feature_dim=16,
    decoder_features=(16, 8),
    decoder_upsample="resize_conv",
    psi_hidden=16,
    dtype="float32",
    conv_impl="xla",
)
SHAPE = (16, 16, 4)
ENV = types.SimpleNamespace(observation_shape=SHAPE, obs_dtype=jnp.float32, num_actions=4)
MAPS = ("map1", "map2")


def _setup(agent, num_seeds=1):
    return types.SimpleNamespace(
        agent=agent,
        net=NET,
        run=RunConfig(num_seeds=num_seeds, seed=3),
        maps=MAPS,
        sources=MAPS,
        env_overrides=({"image_size": 16}, {"image_size": 16}),
        method="sf_rl_transfer",
    )


def _sf_stage1(agent, rng):
    """Stage 1's params and memory: stage 0's pushed into slot 0, as ``Stage.init`` does, with
    the live heads moved off the preserved ones (so Eq. 8 and Eq. 9 differ)."""
    model = trainer.build_model(agent, NET, ENV)
    learner = trainer.make_learner(agent, model, 1, jnp.zeros((1,) + SHAPE))

    abstract = jax.eval_shape(learner.init_params, rng, jnp.zeros((1,) + SHAPE))
    p0, moved = _random_like(abstract, 0), _random_like(abstract, 1)

    @jax.jit
    def make(p0, moved):
        memory = tasks.push_task(tasks.new_memory(p0), p0, 0)
        params = tasks.init_stage_from(p0, 1)
        params["psi"] = jax.tree_util.tree_map(jnp.add, params["psi"], moved["psi"])
        params["omega"] = {"w": params["omega"]["w"] + 3 * moved["omega"]["w"]}
        return params, memory

    return (learner, *make(p0, moved))


def _random_like(abstract, seed):
    """Parameters of ``abstract``'s shapes drawn by numpy (compiling the network's init, or a
    jax.random program per leaf shape, costs tens of seconds on a shared CPU; a policy runs the
    forward pass alone)."""
    gen = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(0.3 * gen.standard_normal(x.shape), x.dtype), abstract)


def _obs(n=6):
    return jax.random.uniform(jax.random.PRNGKey(5), (n,) + SHAPE, maxval=5.0)


def test_sf_export_acts_as_the_learners_test_values_for_current_and_old_tasks(tmp_path):
    agent = AgentConfig(kind="sf_rl", transfer="sf_transfer", max_tasks=3, old_task_eq=9)
    learner, params, memory = _sf_stage1(agent, jax.random.PRNGKey(0))
    ts = types.SimpleNamespace(params=params, memory=memory, hp={"eps_eval": jnp.float32(0.0)})
    path = policy_lib.export_stage(tmp_path, 1, _setup(agent), ts, ENV, [0, 1])
    assert path == os.path.join(tmp_path, "policy", "stage1")
    assert policy_lib.export_stage(tmp_path, 1, _setup(agent), ts, ENV, [0, 1]) == path  # a resumed run's rewrite
    assert sorted(os.listdir(tmp_path / "policy")) == ["stage1"]  # no temporary left
    assert os.stat(path).st_mode & 0o777 == 0o755
    obs, rng = _obs(), jax.random.PRNGKey(1)
    want = {
        (task, eq): np.argmax(jax.jit(lambda o: learner.q_task(params, memory, o, task, 1, eq=eq))(obs), -1)
        for task, eq in ((1, None), (0, 9), (0, 8))
    }
    assert not np.array_equal(want[(0, 9)], want[(1, None)]) or not np.array_equal(want[(0, 8)], want[(1, None)])
    cur = sfjax.load_policy(tmp_path)  # the last stage's current task
    assert (cur.task, cur.task_map, cur.stage, cur.eq, cur.seed) == (1, "map2", 1, None, 3)
    assert "decoder" not in cur.params and cur.memory.phi is None  # what only training reads
    np.testing.assert_array_equal(jax.jit(cur.policy)(obs, rng), want[(1, None)])
    assert int(jax.jit(cur.policy)(obs[2], rng)) == want[(1, None)][2]  # one observation -> one action
    old = sfjax.load_policy(tmp_path, task="map1")  # the configured equation, Eq. 9
    assert (old.task, old.eq) == (0, 9)
    np.testing.assert_array_equal(jax.jit(old.policy)(obs, rng), want[(0, 9)])
    eq8 = sfjax.load_policy(path, task=0, eq=8)
    np.testing.assert_array_equal(jax.jit(eq8.policy)(obs, rng), want[(0, 8)])
    assert old.env_config == {"source": "map1", "overrides": {"image_size": 16}}
    explore = sfjax.load_policy(tmp_path, epsilon=1.0)  # ε = 1: uniform actions
    acts = jax.jit(explore.policy)(_obs(64), rng)
    assert len(set(np.asarray(acts).tolist())) > 1
    with pytest.raises(ValueError, match="eq=7"):
        sfjax.load_policy(tmp_path, task=0, eq=7)
    with pytest.raises(ValueError, match="no learned task on map 'map9'"):
        sfjax.load_policy(tmp_path, task="map9")


def test_a_vmapped_run_keeps_the_seed_axis_and_a_seed_is_picked_by_index(tmp_path):
    agent = AgentConfig(kind="dqn", transfer="none")
    model = trainer.build_model(agent, NET, ENV)
    learner = trainer.make_learner(agent, model, 0, jnp.zeros((1,) + SHAPE))
    abstract = jax.eval_shape(learner.init_params, jax.random.PRNGKey(0), jnp.zeros((1,) + SHAPE))
    per_seed = [_random_like(abstract, s) for s in range(2)]
    params = jax.tree_util.tree_map(lambda *x: np.stack(x), *per_seed)
    ts = types.SimpleNamespace(params=params, memory=None, hp={"eps_eval": np.zeros(2, np.float32)})
    policy_lib.export_stage(tmp_path, 0, _setup(agent, num_seeds=2), ts, ENV, [0])
    obs = _obs(16)
    for s in range(2):
        pol = sfjax.load_policy(tmp_path, seed=s)
        assert (pol.seed, pol.memory) == (3 + s, None)
        want = np.argmax(jax.jit(lambda o: learner.q_task(per_seed[s], None, o, 0, 0))(obs), -1)
        np.testing.assert_array_equal(jax.jit(pol.policy)(obs, jax.random.PRNGKey(0)), want)
    with pytest.raises(ValueError, match="0..1"):
        sfjax.load_policy(tmp_path, seed=2)


def test_a_damaged_or_partial_export_is_refused_naming_the_file(tmp_path):
    agent = AgentConfig(kind="supervised", transfer="none")
    model = trainer.build_model(agent, NET, ENV)
    init = trainer.make_learner(agent, model, 0, None).init_params
    params = _random_like(jax.eval_shape(init, jax.random.PRNGKey(0), jnp.zeros((1,) + SHAPE)), 0)
    ts = types.SimpleNamespace(params=params, memory=None, hp={"eps_eval": jnp.float32(0.0)})
    path = policy_lib.export_stage(tmp_path, 0, _setup(agent), ts, ENV, [0])
    sfjax.load_policy(tmp_path)
    arrays = os.path.join(path, policy_lib.ARRAYS_FILE)
    data = open(arrays, "rb").read()
    with open(arrays, "wb") as f:
        f.write(data[: len(data) // 2])  # cut short
    with pytest.raises(policy_lib.PolicyExportError, match=f"^{re.escape(arrays)}: damaged policy export") as e:
        sfjax.load_policy(tmp_path)
    assert "\n" not in str(e.value)
    flipped = bytearray(data)
    flipped[-1] ^= 1
    with open(arrays, "wb") as f:
        f.write(bytes(flipped))  # same size, other bytes
    with pytest.raises(policy_lib.PolicyExportError, match="damaged policy export"):
        sfjax.load_policy(path)
    os.remove(arrays)
    with pytest.raises(policy_lib.PolicyExportError, match=f"^{re.escape(arrays)}: missing"):
        sfjax.load_policy(tmp_path)
    config = os.path.join(path, policy_lib.CONFIG_FILE)
    text = open(config).read()
    with open(config, "w") as f:
        f.write(text[:40])
    with pytest.raises(policy_lib.PolicyExportError, match=f"^{re.escape(config)}: damaged policy export"):
        sfjax.load_policy(tmp_path)
    os.remove(config)
    with pytest.raises(policy_lib.PolicyExportError, match=f"^{re.escape(config)}: missing"):
        sfjax.load_policy(path)
    assert json.loads(text)["arrays"]["bytes"] == len(data)
