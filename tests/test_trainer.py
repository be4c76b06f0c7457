"""The trainer (sfjax/agent/trainer.py): the update schedule and learning_starts gate, target
copies, what each transfer mode must leave unchanged, no retracing, bit-identical resume from an
orbax checkpoint, vmapped seeds, the supervised learner's matched-updates counters, and learning a
tiny maze to (close to) the A* return.

Compiles dominate the runtime (each stage program contains the MJX env step: tens of seconds on
the shared 2-core CPU), so every stage is a module fixture whose chunks several tests read.
``run_chunk`` donates its input, so fixtures keep host copies (``_host``) of the states they show.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sfjax
from sfjax.agent import trainer
from sfjax.agent.config import SF_RL_PAPER, AgentConfig, NetworkConfig, RunConfig
from sfjax.mazes import astar, parse
from tiers import run_heavy, slow_except

# 4 x 5 cells: a 2 x 3 room, goal in the bottom-right corner; 5 start cells x 4 headings.
TINY = """#####
#...#
#..G#
#####"""

# Tiny widths, but a 3x3x16 conv output: with strides (2, 2, 1) the encoder squeezes a frame stack
# into 8 numbers, reconstruction cannot keep the goal in view and SF-RL fails on most seeds.
NET = NetworkConfig(
    conv_features=(16, 16, 16),
    conv_kernels=(4, 3, 3),
    conv_strides=(2, 1, 1),
    feature_dim=32,
    decoder_features=(32, 16, 16),
    decoder_upsample="resize_conv",
    psi_hidden=64,
    dtype="float32",
)
# Unit stages: 4 envs and update_every 4 -> one update per iteration, one iteration per chunk.
UNIT = AgentConfig(
    kind="sf_rl",
    lr=1e-3,
    batch_size=8,
    target_update_every=3,
    update_every=4,
    learning_starts=8,
    replay_capacity=64,
    eps_decay_steps=100,
    max_tasks=3,
)
UNIT_RUN = RunConfig(num_envs=4, chunk_steps=4, eval_steps=96, eval_envs=4)
# The tests that read the SF-RL stage fixtures (sf0, sf0_history, sf_transfer) run on one xdist
# worker (--dist loadgroup), so those stages compile and run once a test run.
SF_STAGES = pytest.mark.xdist_group("trainer_sf_stages")


def _host(tree):
    return jax.device_get(tree)


def _dev(tree):
    return jax.tree_util.tree_map(jnp.asarray, tree)


def _slot(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def _assert_equal(a, b):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def env():
    return sfjax.make_env(parse(TINY, name="tiny4x5"), image_size=16, obs="rgb", step_limit=20)


# ------------------------------------------------------------------------------ stage 0, SF-RL
@pytest.fixture(scope="module")
def sf0(env):
    return trainer.make_stage(UNIT, NET, UNIT_RUN, env, 0, max_traces=1)


@pytest.fixture(scope="module")
def sf0_history(sf0):
    """[(state, metrics)] after init and after each of 9 chunks (host copies)."""
    ts = sf0.init(jax.random.PRNGKey(0))
    hist = [(_host(ts), None)]
    for _ in range(9):
        ts, m = sf0.run_chunk(ts)
        hist.append((_host(ts), _host(m)))
    return hist


@SF_STAGES
def test_counters_and_learning_starts_gate(sf0_history):
    init = sf0_history[0][0]
    for i, (s, m) in enumerate(sf0_history[1:], start=1):
        env_steps = i * UNIT_RUN.num_envs
        assert int(m["env_steps"]) == env_steps == int(s.env_steps)
        assert int(m["updates"]) == max(0, env_steps - UNIT.learning_starts) // UNIT.update_every
        if env_steps <= UNIT.learning_starts:  # nothing may move before learning starts
            assert int(m["chunk_updates"]) == 0 and np.isnan(m["sf_td"])
            assert float(m["epsilon"]) == UNIT.eps_start
            _assert_equal(s.params, init.params)
            _assert_equal(s.target_params, init.target_params)
            _assert_equal(s.opt_state, init.opt_state)
    s, m = sf0_history[3]  # 12 env steps: the first update
    assert int(m["chunk_updates"]) == 1 and np.isfinite(m["sf_td"]) and np.isfinite(m["recon"])
    for key in ("phi", "decoder", "omega", "psi"):
        assert not _equal(s.params[key], init.params[key]), key
    _assert_equal(s.params["B"], init.params["B"])  # stage 0: B^0 = I is never trained
    assert float(sf0_history[-1][1]["epsilon"]) < UNIT.eps_start


def _online_target(s):
    """What the target network copies (agent.sf_target=full, UNIT's default): θ_φ, θ_ψ and ω."""
    return {key: s.params[key] for key in ("phi", "psi", "omega")}


@SF_STAGES
def test_target_copied_exactly_every_n_updates(sf0_history):
    n = UNIT.target_update_every
    s0 = sf0_history[0][0]
    _assert_equal(s0.target_params, _online_target(s0))  # the target starts as a copy
    prev_target, copies = s0.target_params, []
    for s, m in sf0_history[1:]:
        u = int(m["updates"])
        if u % n == 0 and int(m["chunk_updates"]) == 1:
            _assert_equal(s.target_params, _online_target(s))
            copies.append(u)
        else:
            _assert_equal(s.target_params, prev_target)
            if u > 0:
                for key in ("phi", "psi", "omega"):  # every part moved since the copy
                    assert not _equal(s.target_params[key], s.params[key]), key
        prev_target = s.target_params
    assert copies == [3, 6]


@SF_STAGES
def test_run_chunk_is_traced_once(sf0, sf0_history):
    # chex.assert_max_traces(n=1) (make_stage's max_traces) would have raised on a retrace.
    assert sf0._chunk_fn._cache_size() == 1


@pytest.mark.learning
@SF_STAGES
def test_resume_from_checkpoint_is_bit_identical(sf0, sf0_history, tmp_path):
    import orbax.checkpoint as ocp

    start = sf0_history[-1][0]
    ts, _ = sf0.run_chunk(_dev(start))
    ts, m_straight = sf0.run_chunk(ts)
    straight = _host(ts)

    ts, _ = sf0.run_chunk(_dev(start))
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(tmp_path / "ts", trainer.checkpoint_tree(ts))
    ckpt.wait_until_finished()
    del ts
    restored = sf0.restore_checkpoint(ckpt.restore(tmp_path / "ts", sf0.abstract_checkpoint()))
    ts, m_resumed = sf0.run_chunk(restored)

    assert set(m_straight) == set(m_resumed)
    for key in m_straight:
        np.testing.assert_array_equal(m_straight[key], m_resumed[key], err_msg=key)
    _assert_equal(_host(ts), straight)
    assert sf0._chunk_fn._cache_size() == 1  # a restored state has the same avals


@pytest.mark.learning
@SF_STAGES
def test_loop_checkpoints_restore_runs_the_same_executable(sf0, sf0_history, tmp_path):
    """The training loop's own path (``sfjax.checkpoints.Checkpoints``, restore into
    ``abstract_state()``): the state comes back exact and uncommitted, so ``run_chunk`` reuses its
    executable -- a committed state compiled it twice more, and on the GPU a recompile autotunes
    again and can change the numerics of a resumed run."""
    from sfjax.checkpoints import Checkpoints

    start = sf0_history[-1][0]
    ts, _ = sf0.run_chunk(_dev(start))
    saved = _host(ts)
    ckpts = Checkpoints(tmp_path / "ckpt")
    ckpts.save(7, ts, dict(stage=0))
    ts, m_straight = sf0.run_chunk(ts)
    restored = ckpts.restore(7, sf0.abstract_state())
    ckpts.close()
    _assert_equal(_host(restored), saved)
    assert not any(x.committed for x in jax.tree_util.tree_leaves(restored) if isinstance(x, jax.Array))
    n = sf0._chunk_fn._cache_size()
    ts2, m_resumed = sf0.run_chunk(restored)
    ts3, _ = sf0.run_chunk(ts2)
    assert sf0._chunk_fn._cache_size() == n == 1
    for key in m_straight:
        np.testing.assert_array_equal(m_straight[key], m_resumed[key], err_msg=key)


@SF_STAGES
def test_checkpoint_without_weight_copy_resumes_a_stage_that_keeps_one(env, sf0_history, tmp_path):
    """A checkpoint saved without the weights' working copy (agent.weight_copy=false, or before the
    copy existed) resumes a bf16 stage that keeps one: the loop's restore makes the copy from the
    saved weights and casts ψ⁻, as the updates would have written them, and compiles nothing."""
    from types import SimpleNamespace
    from sfjax.checkpoints import Checkpoints
    from sfjax.cli.loop import Loop

    net = dataclasses.replace(NET, dtype="bfloat16")
    off = trainer.make_stage(dataclasses.replace(UNIT, weight_copy=False), net, UNIT_RUN, env, 0)
    on = trainer.make_stage(UNIT, net, UNIT_RUN, env, 0)
    saved = sf0_history[-1][0]  # fp32 network: the tree of a bf16 one without the copy
    assert jax.tree_util.tree_structure(saved) == jax.tree_util.tree_structure(off.abstract_state())
    ckpts = Checkpoints(tmp_path / "ckpt")
    ckpts.save(3, _dev(saved), dict(stage=0))
    loop = SimpleNamespace(dir=str(tmp_path), template=lambda st, k, how: Loop.template(None, st, k, how))
    ts = Loop.restore(loop, ckpts, 3, on, 0)
    ckpts.close()
    want = on.abstract_state()
    assert jax.tree_util.tree_structure(ts) == jax.tree_util.tree_structure(want)
    for a, b in zip(jax.tree_util.tree_leaves(ts), jax.tree_util.tree_leaves(want)):
        assert (a.shape, a.dtype) == (b.shape, b.dtype)
    bf16 = lambda tree: jax.tree_util.tree_map(lambda x: np.asarray(x).astype(jnp.bfloat16), tree)
    _assert_equal(_host(ts.params), saved.params)
    _assert_equal(_host(ts.compute_params), bf16({k: saved.params[k] for k in ("phi", "decoder", "psi")}))
    t = saved.target_params  # θ_φ⁻ and θ_ψ⁻ in the compute dtype; ω⁻ stays fp32, as ω
    _assert_equal(_host(ts.target_params), {**bf16({k: t[k] for k in ("phi", "psi")}), "omega": t["omega"]})
    _assert_equal(_host(ts.replay), saved.replay)


# ------------------------------------------------------------------------------ stage 1, SF-RL
def _run_stage(stage, prev, rng, chunks, **init_kw):
    ts = stage.init(jax.random.PRNGKey(rng), None if prev is None else _dev(prev), **init_kw)
    states, metrics = [_host(ts)], []
    for _ in range(chunks):
        ts, m = stage.run_chunk(ts)
        states.append(_host(ts))
        metrics.append(_host(m))
    return states, metrics


@pytest.fixture(scope="module")
def sf_transfer(env, sf0_history):
    agent = dataclasses.replace(UNIT, transfer="sf_transfer")
    stage = trainer.make_stage(agent, NET, UNIT_RUN, env, 1, old_envs=(env,))
    prev = sf0_history[-1][0]
    states, metrics = _run_stage(stage, prev, 1, chunks=5)  # 20 env steps: 3 updates
    return stage, prev, states, metrics


@pytest.mark.learning
@SF_STAGES
def test_sf_transfer_init_and_preserved_old_task(sf_transfer):
    stage, prev, states, metrics = sf_transfer
    init, last = states[0], states[-1]
    mem = init.memory
    assert int(mem.k) == 1 and mem.mask.tolist() == [True, False, False]
    # The memory holds stage 0's final network: θφ^0, ψ^0, ω^0.
    _assert_equal(_slot(mem.phi, 0), prev.params["phi"])
    _assert_equal(_slot(mem.psi, 0), _slot(prev.params["psi"], 0))
    np.testing.assert_array_equal(mem.omega[0], prev.params["omega"]["w"])
    # Stage 1 starts from stage 0 (θφ, θd, ω copied; ψ^1 = ψ^0; B = I); fresh counters.
    for key in ("phi", "decoder", "omega"):
        _assert_equal(init.params[key], prev.params[key])
    _assert_equal(_slot(init.params["psi"], 1), _slot(prev.params["psi"], 0))
    eye = np.broadcast_to(np.eye(NET.feature_dim, dtype=np.float32), (3, NET.feature_dim, NET.feature_dim))
    np.testing.assert_array_equal(init.params["B"]["w"], eye)
    assert int(init.env_steps) == int(init.updates) == 0
    # Training stage 1 leaves the memory and task 0's replay slot alone ...
    _assert_equal(last.memory, init.memory)
    np.testing.assert_array_equal(last.replay.frames[0], prev.replay.frames[0])
    for field in ("frames", "time", "ptr", "counts"):  # ... and task 0's goal frames
        np.testing.assert_array_equal(getattr(last.next_frames, field)[0], getattr(prev.next_frames, field)[0])
    assert int(last.replay.counts[0]) == int(prev.replay.counts[0]) > 0
    assert int(last.replay.task) == 1 and int(last.replay.counts[1]) == 5
    # ... and trains heads ψ^0 (Eq. 10, train_old_heads) and ψ^1, and B^0 (Eq. 11), never the
    # unused slot 2 nor B^1 = I.
    assert int(metrics[-1]["updates"]) == 3
    for i, trained in ((0, True), (1, True), (2, False)):
        assert _equal(_slot(last.params["psi"], i), _slot(init.params["psi"], i)) != trained, i
    assert not np.array_equal(last.params["B"]["w"][0], eye[0])
    np.testing.assert_array_equal(last.params["B"]["w"][1:], eye[1:])
    for key in ("sf_td", "reward_loss", "recon", "b_reg"):
        assert np.isfinite(metrics[-1][key]), key


@SF_STAGES
def test_evaluate_old_task_with_its_head(sf_transfer):
    stage, _, states, _ = sf_transfer
    ev = stage.evaluate(_dev(states[-1]), jax.random.PRNGKey(3), 0)  # Eq. 8 on task 0's map
    assert set(ev) == {"reward_mean", "reward_std", "episodes", "success_rate", "steps_mean"}
    # 24 steps per env > the 20-step limit: every env finishes at least one episode.
    assert ev["episodes"] >= UNIT_RUN.eval_envs
    assert np.isfinite(ev["reward_mean"]) and 0.0 <= ev["success_rate"] <= 1.0
    with pytest.raises(ValueError, match="task must be in"):
        stage.evaluate(_dev(states[-1]), jax.random.PRNGKey(3), 2)


def _assert_same_tests(together, alone):
    assert len(together) == len(alone)
    for a, b in zip(together, alone):
        assert set(a) == set(b)
        np.testing.assert_array_equal(a["episodes"], b["episodes"])
        for key in a:
            np.testing.assert_allclose(a[key], b[key], rtol=1e-6, err_msg=key)


@pytest.mark.slow  # the tests of two tasks in one loop: python -m sfjax.bench eval's form only
@SF_STAGES
def test_evaluate_tasks_together_gives_each_task_s_own_test(sf_transfer):
    """The tests of tasks 0 and 1 in one loop (``python -m sfjax.bench eval`` times it against one
    after another) give each the numbers of its own test: a task whose test ended steps on while
    the other's goes on, and counts nothing more."""
    stage, _, states, _ = sf_transfer
    ts = _dev(states[-1])
    keys = [jax.random.PRNGKey(3), jax.random.PRNGKey(4)]
    alone = [stage.evaluate(ts, keys[0], 0), stage.evaluate(ts, keys[1], 1)]
    _assert_same_tests(stage.evaluate_tasks(ts, keys, [0, 1]), alone)
    with pytest.raises(ValueError, match="one key per task"):
        stage.evaluate_tasks(ts, keys[:1], [0, 1])


@SF_STAGES
def test_evaluate_runs_the_window_s_episodes_to_their_end(env, sf0_history):
    """A window of one step per env counts exactly each env's first episode, however long."""
    run = dataclasses.replace(UNIT_RUN, eval_steps=UNIT_RUN.eval_envs)
    stage = trainer.make_stage(UNIT, NET, run, env, 0)
    ev = stage.evaluate(_dev(sf0_history[-1][0]), jax.random.PRNGKey(5), 0)
    assert ev["episodes"] == run.eval_envs
    assert 1 <= ev["steps_mean"] <= env.step_limit
    # an untrained policy on the unit maze mostly runs to the step limit: those episodes count
    assert ev["steps_mean"] > 1.5


@SF_STAGES
def test_old_task_final_test_with_either_equation(sf_transfer):
    """An old task can be tested with Eq. 8 (live heads) and Eq. 9 (preserved heads); with the
    stage's initial state (B = I, live head 0 = preserved head 0) both give the same episodes."""
    stage, _, states, _ = sf_transfer
    assert stage.old_task_eqs(0) == (9, 8) and stage.old_task_eqs(1) == ()  # the default, Eq. 9, first
    init = _dev(states[0])
    r8, r9 = stage.final_test(init, 0, eq=8), stage.final_test(init, 0, eq=9)
    assert r8 == r9 and r8["episodes"] == UNIT_RUN.final_test_episodes
    last = _dev(states[-1])
    greedy = stage.final_test(last, 0)
    assert greedy == stage.final_test(last, 0, eq=stage.learner.eq)
    with pytest.raises(ValueError, match="eq=9 is not one of"):
        stage.final_test(last, 1, eq=9)
    # run.final_test_eps: the same program at another ε (a value of hp, not traced into it)
    at_eps = stage.final_test(stage.with_test_eps(last, 1.0), 0)  # ε = 1: the uniform random walk
    assert stage._final_test_fn(0)._cache_size() == 1 and float(last.hp["eps_eval"]) == 0.0
    assert at_eps != greedy and at_eps["episodes"] == UNIT_RUN.final_test_episodes


@pytest.mark.slow  # the compile-ahead family (the stage's tests from shapes alone)
@SF_STAGES
def test_precompiled_final_tests_are_the_programs_final_test_runs(env, sf_transfer):
    """Stage.precompile_tests (what sfjax.train runs in a background thread) compiles every
    (task, equation) program from shapes alone; final_test then neither traces nor compiles again
    and gives what a fresh stage gives."""
    stage, _, states, _ = sf_transfer
    ts = _dev(states[-1])
    fresh = trainer.make_stage(
        dataclasses.replace(UNIT, transfer="sf_transfer"), NET, UNIT_RUN, env, 1, old_envs=(env,)
    )
    traces = []
    one = fresh._test_one
    fresh._test_one = lambda *a, **kw: (traces.append(a[3:]), one(*a, **kw))[1]
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), ts)
    assert fresh.precompile_tests(abstract) == 3  # task 0 with Eq. 8 and Eq. 9, task 1
    assert len(traces) == 3
    for task, eq in ((0, None), (0, 9 if fresh.old_task_eqs(0)[0] == 8 else 8), (1, None)):
        got = fresh.final_test(ts, task, eq=eq)
        assert got == stage.final_test(ts, task, eq=eq), (task, eq)
    assert len(traces) == 3  # no retrace (and so no recompile) at test time


@pytest.mark.slow  # two stages' programs compiled twice over; the precompiled-tests check stays
def test_compile_jobs_compile_the_programs_the_stage_then_runs(env):
    """Stage.compile_jobs (what sfjax.train runs in worker threads from a stage's start): after its
    jobs ran, in threads, from shapes alone, evaluate, run_chunk and final_test compile nothing;
    without them each compiles. (Each stage has a ψ width no other test uses: JAX reuses an
    executable compiled in the process for the same program, whichever jit object asked.)"""
    import concurrent.futures

    def calls(stage, ts):
        rng = jax.random.PRNGKey(5)
        _COMPILES[:] = ["counting"]
        stage.evaluate(ts, rng, 0)
        stage.final_test(ts, 0)
        jax.block_until_ready(stage.run_chunk(ts))
        n = len(_COMPILES) - 1
        _COMPILES.clear()
        return n

    with_jobs = trainer.make_stage(UNIT, dataclasses.replace(NET, psi_hidden=48), UNIT_RUN, env, 0)
    ts = with_jobs.init(jax.random.PRNGKey(0))
    jobs = with_jobs.compile_jobs(trainer.shapes_of(ts))
    assert {part: len(j) for part, j in jobs.items()} == dict(eval=1, chunk=1, final=1)
    with concurrent.futures.ThreadPoolExecutor(3) as pool:
        for f in [pool.submit(job) for part_jobs in jobs.values() for job in part_jobs]:
            f.result()
    assert calls(with_jobs, ts) == 0
    inline = trainer.make_stage(UNIT, dataclasses.replace(NET, psi_hidden=40), UNIT_RUN, env, 0)
    assert calls(inline, inline.init(jax.random.PRNGKey(0))) >= 3


@pytest.mark.slow  # two stages' programs compiled twice over; the precompiled-tests check stays
def test_next_stage_compiles_ahead_from_its_abstract_state(env):
    """sfjax.train queues stage k+1's compile jobs for ``abstract_state()`` while stage k trains;
    the TrainState stage k+1 then builds from stage k's has exactly those shapes: its periodic tests
    (old task and new), final test and chunk compile nothing."""
    import concurrent.futures

    net = dataclasses.replace(NET, psi_hidden=56)  # a width no other test compiles
    agent = dataclasses.replace(UNIT, transfer="sf_transfer")
    stage0 = trainer.make_stage(agent, net, UNIT_RUN, env, 0)
    stage1 = trainer.make_stage(agent, net, UNIT_RUN, env, 1, old_envs=(env,))
    jobs = stage1.compile_jobs(stage1.abstract_state(), [0, 1])
    assert len(jobs["eval"]) == 2
    with concurrent.futures.ThreadPoolExecutor(3) as pool:
        for f in [pool.submit(job) for part_jobs in jobs.values() for job in part_jobs]:
            f.result()
    ts = stage1.init(jax.random.PRNGKey(1), stage0.init(jax.random.PRNGKey(0)))
    _COMPILES[:] = ["counting"]
    rng = jax.random.PRNGKey(5)
    for task in (0, 1):  # what sfjax.train tests with
        stage1.evaluate(ts, rng, task)
    stage1.final_test(ts, 1)
    jax.block_until_ready(stage1.run_chunk(ts))
    n = len(_COMPILES) - 1
    _COMPILES.clear()
    assert n == 0


_COMPILES: list = []  # while it starts with "counting", every XLA compile appends to it
jax.monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: (
        _COMPILES.append(name)
        if _COMPILES[:1] == ["counting"] and name == "/jax/core/compile/backend_compile_duration"
        else None
    )
)


@pytest.mark.learning
@SF_STAGES
def test_omega_transfer_trains_only_omega(env, sf0_history):
    agent = dataclasses.replace(UNIT, transfer="omega")
    stage = trainer.make_stage(agent, NET, UNIT_RUN, env, 1, old_envs=(env,))
    states, metrics = _run_stage(stage, sf0_history[-1][0], 2, chunks=4)  # 2 updates
    init, last = states[0], states[-1]
    assert int(metrics[-1]["updates"]) == 2
    for key in ("phi", "decoder", "psi", "B"):
        _assert_equal(last.params[key], init.params[key])
    assert not np.array_equal(last.params["omega"]["w"], init.params["omega"]["w"])
    _assert_equal(last.memory, init.memory)
    assert set(stage.learner.loss_keys) == {"reward_loss", "feat_grad_norm", "feat_clipped"}  # no SF step, no decoder


@pytest.mark.parametrize(
    "overrides",
    [
        # the paper's form where the learning form refuses the setting (two passes, literal Eq. 10:
        # the Q loss is a term of the fused pass)
        dict(old_head_data="own", **SF_RL_PAPER),
        dict(old_head_data="own", sf_q_weight=0.0),  # the full target with literal Eq. 10
        dict(old_head_data="own", train_old_heads=False, double_dqn=True, **SF_RL_PAPER),
        dict(transfer="omega_psi"),
        dict(goal_samples=4),
        dict(goal_samples=4, fused_update=False, **SF_RL_PAPER),
        dict(goal_samples=4, transfer="omega"),
        dict(goal_samples=4, goal_transitions=4),
        dict(goal_transitions=4, fused_update=False, **SF_RL_PAPER),
        dict(sf_q_weight=1.0, double_dqn=True, goal_transitions=4),
    ],
)
def test_sf_update_variants_trace(env, overrides):
    """Every option combination traces to an update that keeps the TrainState's avals."""
    agent = dataclasses.replace(UNIT, **{"transfer": "sf_transfer", **overrides})
    stage = trainer.make_stage(agent, NET, UNIT_RUN, env, 1, old_envs=(env,))
    abstract = stage.abstract_state()
    out, losses = jax.eval_shape(stage.learner.update, abstract)
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(abstract)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(abstract)):
        assert (a.shape, a.dtype) == (b.shape, b.dtype)
    assert set(losses) == set(stage.learner.loss_keys)
    assert abstract.next_frames is not None  # the goal steps' arrival frames D_R is built from


def _sf_stage_and_last_state(request, which):
    """("stage0" | "sf_transfer") -> (its Stage, its last history state on the device)."""
    if which == "stage0":
        return request.getfixturevalue("sf0"), _dev(request.getfixturevalue("sf0_history")[-1][0])
    stage, _, states, _ = request.getfixturevalue("sf_transfer")
    return stage, _dev(states[-1])


@SF_STAGES  # every shape in the second tier: the default run's learning tests train the fused form
@pytest.mark.parametrize("which,goal_samples", slow_except([("stage0", 0), ("sf_transfer", 0), ("stage0", 8)], keep=()))
def test_fused_update_equals_two_passes(request, which, goal_samples):
    """agent.fused_update (the default): one pass gives exactly the gradients and losses of the
    Eq. 6 / 10 step and the Eq. 7 / 11 step computed apart on the same batch; with goal arrivals
    in D_R (agent.goal_samples), on the batch's arrival states and those."""
    from sfjax.agent import replay as replay_lib, update as U

    stage, s = _sf_stage_and_last_state(request, which)
    # the two steps of the paper's update (the Q loss, agent.sf_q_weight, is a term of the fused
    # pass alone: test_sf_q_weight_adds_dqn_loss_on_psi_omega_into_phi); the full target network
    L = U.SFLearner(dataclasses.replace(stage.agent, sf_q_weight=0.0), stage.model, stage.k)
    assert L.fused and L.full_target and set(L.loss_keys) >= {"sf_td", "reward_loss", "recon"}
    k1, k2 = jax.random.split(jax.random.PRNGKey(7))
    B = UNIT.batch_size
    batch = U.with_arrival(replay_lib.sample(s.replay, k1, B), s.next_frames)
    ob = U.arrival_reward_data(replay_lib.sample_all_tasks(s.replay, k2, B), s.next_frames) if L.b_term else None
    goal = None
    rb = U.reward_data_of(batch)
    if goal_samples:
        goal = replay_lib.sample_goal_arrivals(s.replay, s.next_frames, jax.random.PRNGKey(8), goal_samples)
        assert bool(goal.valid.all()) and bool((goal.reward > 0).all())  # the history has reached the goal
        rb = U.concat_batches(rb, goal)
    l_sf, g_psi, terms, g_feat = jax.jit(L.fused_grads)(s.params, s.target_params, s.memory, batch, ob, s.hp, goal)
    l_sf2, g_psi2 = jax.value_and_grad(L._sf_loss)(
        s.params["psi"], s.params, s.target_params, s.memory, batch, s.hp["gamma"]
    )
    train_p = {key: s.params[key] for key in L.feat_keys}
    (_, terms2), g_feat2 = jax.value_and_grad(L._feat_loss, has_aux=True)(train_p, s.params, s.memory, rb, ob, s.hp)
    if goal_samples:  # the goal states are in the Eq. 7 step: its loss differs from the batch's alone
        (_, terms3), _ = jax.value_and_grad(L._feat_loss, has_aux=True)(
            train_p, s.params, s.memory, U.reward_data_of(batch), ob, s.hp
        )
        assert abs(float(terms3["reward_loss"]) - float(terms2["reward_loss"])) > 1e-6
        # the learner's own update draws them (its batch as without: the goal key is folded from it)
        L2 = U.SFLearner(dataclasses.replace(L.agent, goal_samples=goal_samples), L.model, L.k)
        (_, la), (_, lb) = jax.jit(L.update)(s), jax.jit(L2.update)(s)
        assert float(la["sf_td"]) == float(lb["sf_td"])
        assert float(la["reward_loss"]) != float(lb["reward_loss"])
        # agent.goal_transitions: goal transitions join the Eq. 6 batch (and, fused, D_R)
        L3 = U.SFLearner(dataclasses.replace(L.agent, goal_transitions=goal_samples), L.model, L.k)
        _, lc = jax.jit(L3.update)(s)
        assert float(lc["sf_td"]) != float(la["sf_td"]) and float(lc["reward_loss"]) != float(la["reward_loss"])
    assert float(l_sf2) > 0 and max(float(jnp.abs(g).max()) for g in jax.tree_util.tree_leaves(g_psi2)) > 0
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=1e-7)
    close(l_sf, l_sf2)
    jax.tree_util.tree_map(close, terms, terms2)
    jax.tree_util.tree_map(close, g_psi, g_psi2)
    jax.tree_util.tree_map(close, g_feat, g_feat2)
    if L.b_term:
        assert float(jnp.abs(g_feat["B"]["w"][0]).max()) > 0  # Eq. 11's B^0 term is in the pass


@SF_STAGES
@pytest.mark.parametrize("which", ["stage0", "sf_transfer"])
def test_full_target_network_gives_eq6_its_cumulant_bootstrap_and_action(request, which):
    """agent.sf_target=full: Eq. 6's cumulant is φ⁻(s'), its bootstrap ψ⁻(φ⁻(s'), a*) with a* greedy
    on ψ⁻(φ⁻(s'))ᵀω⁻; the online ψ reads the online φ(s). Checked against losses.sf_td_loss on
    inputs computed apart, and against sf_target=psi, which reads φ(s') and ω of the online net."""
    from sfjax.agent import losses as Ls, replay as replay_lib, tasks as T, update as U

    stage, s = _sf_stage_and_last_state(request, which)
    L = stage.learner
    P = U.SFLearner(dataclasses.replace(stage.agent, sf_target="psi"), stage.model, stage.k)
    assert L.full_target and not P.full_target
    batch = U.with_arrival(replay_lib.sample(s.replay, jax.random.PRNGKey(5), UNIT.batch_size), s.next_frames)
    m, k = L.model, L.k
    # a target that differs from the online weights in each part (the fixture's may have just copied)
    t = s.target_params
    t = {"phi": jax.tree_util.tree_map(lambda x: 1.1 * x, t["phi"]), "psi": t["psi"], "omega": {"w": -t["omega"]["w"]}}
    phi = lambda p, o: m.apply({"params": {**s.params, "phi": p}}, o, method=m.phi)
    psi = lambda p, x: m.apply({"params": {**s.params, "psi": p}}, x, method=m.psi_all)  # [B, K, A, d]
    phi_s, phi_t2 = phi(s.params["phi"], batch.obs), phi(t["phi"], batch.next_obs)
    phi_s2 = phi(s.params["phi"], batch.next_obs)
    assert float(jnp.abs(phi_t2 - phi_s2).max()) > 1e-4  # the copy lags the online encoder
    mask = np.asarray(T.sf_head_mask(s.memory, only_current=not UNIT.train_old_heads))

    def want(omega_k, psi_tg_params, phi_next):
        omegas = T.all_omegas({"omega": {"w": omega_k}}, s.memory)
        on, tg = psi(s.params["psi"], phi_s), psi(psi_tg_params, phi_next)
        heads = range(omegas.shape[0]) if L.multihead else [k]
        per = []
        for b in range(batch.action.shape[0]):
            per.append(
                sum(
                    (mask[i] if L.multihead else 1.0)
                    * Ls.sf_td_loss(
                        phi_s[b],
                        batch.action[b],
                        s.hp["gamma"] * batch.discount[b],
                        phi_next[b],
                        on[b, i],
                        tg[b, i],
                        omegas[i],
                    )
                    for i in heads
                )
            )
        per = jnp.stack(per)
        return float(jnp.sum(per * batch.valid) / jnp.maximum(jnp.sum(batch.valid), 1))

    got = float(L._sf_loss(s.params["psi"], s.params, t, s.memory, batch, s.hp["gamma"]))
    np.testing.assert_allclose(got, want(t["omega"]["w"], t["psi"], phi_t2), rtol=1e-5)
    paper = float(P._sf_loss(s.params["psi"], s.params, t["psi"], s.memory, batch, s.hp["gamma"]))
    np.testing.assert_allclose(paper, want(s.params["omega"]["w"], t["psi"], phi_s2), rtol=1e-5)
    assert abs(got - paper) > 1e-4


@pytest.mark.slow  # the default form trains with it: the learning test of the default run covers it
@pytest.mark.parametrize("which", [("stage0",), ("sf_transfer",)], ids=["stage0", "sf_transfer"])
def test_sf_q_weight_adds_dqn_loss_on_psi_omega_into_phi(request, which):
    """agent.sf_q_weight: the fused pass adds λ·DQN's loss on Q = ψ(φ_s, a)ᵀω (true r_t, target
    ψ⁻ᵀω) of head k. Its value is DQN's loss computed apart on the network's own Q; its gradient
    reaches θ_ψ and θ_φ (and the decoder not, ω not), and λ = 0 leaves the paper's gradients."""
    from sfjax.agent import losses as Ls, replay as replay_lib, update as U

    stage, s = _sf_stage_and_last_state(request, which)
    L0 = U.SFLearner(dataclasses.replace(stage.agent, sf_q_weight=0.0), stage.model, stage.k)
    L1 = U.SFLearner(dataclasses.replace(L0.agent, sf_q_weight=2.0), L0.model, L0.k)
    assert set(L1.loss_keys) == set(L0.loss_keys) | {"sf_q"}
    batch = U.with_arrival(replay_lib.sample(s.replay, jax.random.PRNGKey(7), UNIT.batch_size), s.next_frames)
    ob = (
        U.arrival_reward_data(
            replay_lib.sample_all_tasks(s.replay, jax.random.PRNGKey(8), UNIT.batch_size), s.next_frames
        )
        if L0.b_term
        else None
    )
    _, g_psi0, terms0, g_feat0 = jax.jit(L0.fused_grads)(s.params, s.target_params, s.memory, batch, ob, s.hp)
    _, g_psi1, terms1, g_feat1 = jax.jit(L1.fused_grads)(s.params, s.target_params, s.memory, batch, ob, s.hp)
    # the term, apart: head k's Q from the network's own q method, the target from the target
    # network's own q: ψ⁻(φ⁻(s'))ᵀω⁻ (agent.sf_target=full), none of it from the online weights
    m, k = L0.model, L0.k
    assert L0.full_target
    q_on = m.apply({"params": s.params}, batch.obs, k, method=m.q)
    q_tg = m.apply({"params": {**s.params, **s.target_params}}, batch.next_obs, k, method=m.q)
    per = jax.vmap(Ls.dqn_loss, (0, 0, 0, 0, 0, None, None))(
        q_on, batch.action, batch.reward, s.hp["gamma"] * batch.discount, q_tg, None, 1.0
    )
    want = float(jnp.sum(per * batch.valid) / jnp.maximum(jnp.sum(batch.valid), 1))
    assert want > 0
    np.testing.assert_allclose(float(terms1["sf_q"]), want, rtol=1e-5)
    for key in terms0:
        np.testing.assert_allclose(np.asarray(terms1[key]), np.asarray(terms0[key]), rtol=1e-6)
    moved = lambda a, b: max(
        float(jnp.abs(x - y).max()) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
    )
    assert moved(g_feat1["phi"], g_feat0["phi"]) > 0 and moved(g_psi1, g_psi0) > 0
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
        {key: g_feat1[key] for key in ("omega", "decoder")},
        {key: g_feat0[key] for key in ("omega", "decoder")},
    )
    # a setting it cannot join is refused before any compile
    with pytest.raises(ValueError, match="sf_q_weight is a term of the fused update"):
        U.SFLearner(dataclasses.replace(L0.agent, sf_q_weight=1.0, fused_update=False), L0.model, L0.k)


@pytest.mark.kernels
def test_gemm_kernel_layout_trains_the_same_network(env):
    """network.kernel_layout=gemm stores the deconv kernels in their GEMM's order: the same draws
    re-ordered, so from the same key the stage acts, learns and tests the same. Three chunks
    (updates included) give the same losses, and the same parameters and Adam moments once the
    kernels are put back in [kh, kw, cin, cout]."""
    from sfjax.kernels import conv

    net_h = dataclasses.replace(NET, decoder_upsample="deconv", conv_impl="matmul")
    net_g = dataclasses.replace(net_h, kernel_layout="gemm")
    runs = []
    for net in (net_h, net_g):
        stage = trainer.make_stage(UNIT, net, UNIT_RUN, env, 0)
        ts, ms = stage.init(jax.random.PRNGKey(0)), []
        for _ in range(3):
            ts, m = stage.run_chunk(ts)
            ms.append(_host(m))
        runs.append((_host(ts), ms))
    (th, mh), (tg, mg) = runs
    assert int(th.updates) > 0
    assert any(k.ndim == 6 for k in jax.tree_util.tree_leaves(tg.params["decoder"]))
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    jax.tree_util.tree_map(close, conv.tree_to_hwio(tg.params, th.params), th.params)
    jax.tree_util.tree_map(close, conv.tree_to_hwio(tg.opt_state, th.opt_state), th.opt_state)
    jax.tree_util.tree_map(close, mg, mh)


@pytest.mark.kernels
# the kernels interpreted inside six chunks: -m slow (tests/test_implicit_*.py interpret them alone)
@pytest.mark.parametrize("impl", ["xla", pytest.param("interpret", marks=pytest.mark.slow)])
def test_the_kernel_forms_train_the_same_network(monkeypatch, impl):
    """network.conv_impl=implicit and =chain (kernel_layout=gemm) are the matmul form's network
    computed by other kernels: from the same key, six chunks (acting, updates, the ψ⁻ copy) give
    the same losses, parameters and Adam moments in float32, with the kernels' XLA reference
    (``impl='auto'`` on a CPU) and with the Pallas kernels themselves in the interpreter. A 32x32
    frame, so that the decoder's last two layers (from 8x8 up) do run as one chain."""
    from sfjax.kernels import conv, implicit_chain, implicit_gemm

    env32 = sfjax.make_env(parse(TINY, name="tiny4x5"), image_size=32, obs="rgb", step_limit=20)
    monkeypatch.setattr(implicit_gemm, "AUTO_IMPL", impl)  # what the layers' impl='auto' calls take
    dc, chained = implicit_chain.deconv_chain, []
    monkeypatch.setattr(
        implicit_chain, "deconv_chain", lambda x, ks, *a, **k: chained.append(len(ks)) or dc(x, ks, *a, **k)
    )
    runs = {}
    for form in ("matmul", "implicit", "chain"):
        net = dataclasses.replace(NET, decoder_upsample="deconv", conv_impl=form, kernel_layout="gemm")
        stage = trainer.make_stage(UNIT, net, UNIT_RUN, env32, 0)
        ts, ms = stage.init(jax.random.PRNGKey(0)), []
        for _ in range(6):
            ts, m = stage.run_chunk(ts)
            ms.append(_host(m))
        runs[form] = (_host(ts), ms)
    assert chained and set(chained) == {2}  # the chain ran, over up_2 and up_3
    (tm, mm) = runs["matmul"]  # each form's GEMM layout of the decoder's kernels, back in hwio
    assert int(tm.updates) >= 4  # past learning_starts and a ψ⁻ copy (every 3 updates)
    hw_p, hw_o = conv.tree_to_hwio(tm.params), conv.tree_to_hwio(tm.opt_state)  # matmul's: taps order
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5)
    for form in ("implicit", "chain"):
        t, m = runs[form]
        jax.tree_util.tree_map(close, conv.tree_to_hwio(t.params, hw_p), hw_p)
        jax.tree_util.tree_map(close, conv.tree_to_hwio(t.opt_state, hw_o), hw_o)
        jax.tree_util.tree_map(close, m, mm)


def _with_copy(learner, s):
    """State ``s`` (kept without a copy) as ``learner`` keeps it: the weights' working copy, the
    target (SF-RL) / Q⁻ (DQN) in bf16."""
    like = jax.eval_shape(learner.init_target, s.params)  # bf16 but an SF target's ω⁻ (fp32)
    target = jax.tree_util.tree_map(lambda x, t: x.astype(t.dtype), s.target_params, like)
    return s.replace(compute_params=learner.working_copy(s.params), target_params=target)


@SF_STAGES
@pytest.mark.parametrize(
    "which",
    slow_except([("sf_transfer",), ("sf_transfer_unfused",), ("dqn",)], keep=()),
    ids=["sf_transfer", "sf_transfer_unfused", "dqn"],
)
def test_weight_copy_updates_as_the_casts_inside(request, env, which):
    """agent.weight_copy (bf16 network): the update reads a bf16 copy of the weights kept in the
    state instead of casting the fp32 weights inside; one update from the same state gives the same
    losses, fp32 weights and Adam moments as the casts inside, and leaves the copy equal to the cast
    of the new weights (ω and B, which SF-RL multiplies in fp32, are not in it) and ψ⁻ in bf16."""
    from sfjax.agent import update as U

    stage, _, states, _ = request.getfixturevalue("sf_transfer")
    s = _dev(states[-1])
    bf16 = stage.model.clone(dtype=jnp.bfloat16)
    if which == "dqn":  # DQN's network and optimiser on the same replay
        agent = dataclasses.replace(stage.agent, kind="dqn", transfer="none")
        model = trainer.build_model(agent, dataclasses.replace(NET, dtype="bfloat16"), env)
        make = lambda a: U.DQNLearner(a, model, 0, None)
        params = make(agent).init_params(jax.random.PRNGKey(3), s.env_state.obs)
        s = s.replace(params=params, target_params=params, opt_state=make(agent).init_opt(params), memory=None)
    else:  # the paper's form: every weight is read once by the differentiated pass (see below)
        agent = dataclasses.replace(stage.agent, fused_update=which == "sf_transfer", **SF_RL_PAPER)
        make = lambda a: U.SFLearner(a, bf16, stage.k)
        s_full, s = s, s.replace(target_params=s.target_params["psi"])  # its target: a copy of ψ alone
    off, on = make(dataclasses.replace(agent, weight_copy=False)), make(agent)
    assert agent.weight_copy and off.working_copy(s.params) is None
    want, want_l = jax.jit(off.update)(s)
    got, got_l = jax.jit(on.update)(_with_copy(on, s))
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-8)
    jax.tree_util.tree_map(close, (got.params, got.opt_state, got_l), (want.params, want.opt_state, want_l))
    if which == "sf_transfer":
        # The learning form (the default): the copy sums some gradients in bf16 where the casts
        # inside sum them in fp32 (θ_φ and θ_ψ are read twice, by Eq. 6 / 7 and by the Q loss), so
        # Adam's moments differ by bf16's rounding of those sums (up to about 1% of an element on
        # this network); the weights and losses agree as checked here.
        form = {k: getattr(AgentConfig(), k) for k in SF_RL_PAPER}
        q_off, q_on = (make(dataclasses.replace(a, **form)) for a in (off.agent, on.agent))
        want_q, want_ql = jax.jit(q_off.update)(s_full)
        got_q, got_ql = jax.jit(q_on.update)(_with_copy(q_on, s_full))
        # to 1% of the one Adam step (lr 1e-3) the update takes: the moments' rounding shows in it
        near = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
        jax.tree_util.tree_map(near, (got_q.params, got_ql), (want_q.params, want_ql))
        assert not _equal(_host(got_q.params), _host(got.params))  # the two forms' updates differ
    assert not _equal(_host(want.params), _host(s.params))  # the update moved something
    copy = got.compute_params
    assert set(copy) == set(s.params) - set(on.fp32_keys)
    assert which == "dqn" or {"omega", "B"} <= set(s.params) - set(copy)
    _assert_equal(copy, jax.tree_util.tree_map(lambda x: x.astype(jnp.bfloat16), {k: got.params[k] for k in copy}))
    # ψ⁻ (the paper's form) / Q⁻ in bf16; the learning form's target: θ_φ⁻, θ_ψ⁻ in bf16, ω⁻ in fp32
    assert {x.dtype for x in jax.tree_util.tree_leaves(got.target_params)} == {jnp.dtype(jnp.bfloat16)}
    if which == "sf_transfer":
        t = got_q.target_params
        assert {x.dtype for x in jax.tree_util.tree_leaves((t["phi"], t["psi"]))} == {jnp.dtype(jnp.bfloat16)}
        assert t["omega"]["w"].dtype == jnp.float32  # ω⁻ scores a* in fp32


def test_stage_argument_errors(env):
    stage = trainer.make_stage(
        dataclasses.replace(UNIT, transfer="sf_transfer"), NET, UNIT_RUN, env, 1, old_envs=(env,)
    )
    with pytest.raises(ValueError, match="needs prev"):
        stage.init(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="old_envs"):
        trainer.make_stage(UNIT, NET, UNIT_RUN, env, 1)
    with pytest.raises(ValueError, match="not valid for agent"):
        trainer.make_stage(dataclasses.replace(UNIT, transfer="finetune"), NET, UNIT_RUN, env, 1, old_envs=(env,))
    with pytest.raises(ValueError, match="unknown hyperparameter"):
        trainer.make_stage(UNIT, NET, UNIT_RUN, env, 0).init(jax.random.PRNGKey(0), hparams={"learning_rate": 1.0})


# --------------------------------------------------------------------- DQN, seeds, fix_features
@pytest.fixture(scope="module")
def dqn_fix(env):
    """DQN-FixFeature's stage 1 at 2 vmapped seeds (per-seed lr), 3 envs and an update every 2 env
    steps: 1.5 updates per iteration, alternating 1 and 2. (agent, stage, prev, states, metrics)."""
    agent = AgentConfig(
        kind="dqn",
        lr=1e-3,
        batch_size=8,
        target_update_every=2,
        update_every=2,
        learning_starts=6,
        replay_capacity=60,
        eps_decay_steps=100,
    )
    run = RunConfig(num_envs=3, chunk_steps=3, num_seeds=2)
    prev = trainer.make_stage(agent, NET, run, env, 0).init(jax.random.PRNGKey(4))
    stage = trainer.make_stage(dataclasses.replace(agent, transfer="fix_features"), NET, run, env, 1, old_envs=(env,))
    states, metrics = _run_stage(stage, _host(prev), 5, chunks=5, hparams={"lr": [1e-3, 3e-3]})
    return agent, stage, prev, states, metrics


@pytest.mark.learning
def test_dqn_fix_features_vmapped_seeds_fractional_update_ratio(dqn_fix):
    agent, stage, prev, states, metrics = dqn_fix
    init, last = states[0], states[-1]
    assert all(x.shape[0] == 2 for x in jax.tree_util.tree_leaves(last))
    np.testing.assert_allclose(last.hp["lr"], [1e-3, 3e-3])
    for i, m in enumerate(metrics, start=1):
        due = max(0, 3 * i - agent.learning_starts) // agent.update_every
        np.testing.assert_array_equal(m["updates"], [due, due])
        assert m["dqn"].shape == (2,)
        if int(m["chunk_updates"][0]):  # the trained leaves' gradient norm (grad_stats), per seed
            assert (np.asarray(m["q_grad_norm"]) > 0).all() and m["q_clipped"].shape == (2,)
    assert [int(m["chunk_updates"][0]) for m in metrics] == [0, 0, 1, 2, 1]
    _assert_equal(init.params, _host(prev.params))  # finetune / fix_features start from k-1
    for name, p in last.params["phi"].items():
        same = _equal(p, init.params["phi"][name])
        assert same == name.startswith("conv_"), name  # conv frozen, the 512-unit layer trains
    assert not _equal(last.params["q"], init.params["q"])
    assert not _equal(_slot(last.params, 0), _slot(last.params, 1))  # seeds are independent
    assert last.memory is None and last.next_frames is None


@pytest.mark.slow  # three more test programs (each task alone, both together)
def test_dqn_vmapped_seeds_test_both_tasks_in_one_program(dqn_fix):
    """Both tasks' tests in one program give each vmapped seed each task's own numbers."""
    _, stage, _, states, _ = dqn_fix
    last = states[-1]
    keys = [jax.random.PRNGKey(6), jax.random.PRNGKey(7)]
    alone = [stage.evaluate(_dev(last), keys[i], i) for i in (0, 1)]
    assert alone[0]["episodes"].shape == (2,)
    _assert_same_tests(stage.evaluate_tasks(_dev(last), keys, [0, 1]), alone)


@pytest.mark.slow  # two more stage programs at 2 seeds; the DQN test below has vmapped seeds by default
@SF_STAGES
def test_per_seed_keys_give_each_vmapped_seed_its_one_seed_stage(env, sf0):
    """[S] keys (the CLI's, sfjax.cli.loop.Loop.key) make vmapped seed i the one-seed stage of key i:
    the same init, the same chunks up to vmap's rounding, the same periodic test."""
    stage2 = trainer.make_stage(UNIT, NET, dataclasses.replace(UNIT_RUN, num_seeds=2), env, 0)
    keys = [jax.random.PRNGKey(3), jax.random.PRNGKey(8)]
    ts2 = stage2.init(jnp.stack(keys))
    ts1 = [sf0.init(k) for k in keys]
    for i in (0, 1):
        # The init draws and the env's reset: the same values from two programs. At XLA's -O0 (the
        # suite's flags) the initialisers' scaling rounds differently in the vmapped program, 3e-8
        # apart (one ulp); a wrong key would draw other numbers altogether, O(0.1) apart.
        for a, b in zip(jax.tree_util.tree_leaves(_slot(_host(ts2), i)), jax.tree_util.tree_leaves(_host(ts1[i]))):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    for _ in range(4):  # learning starts at 8 env steps: two chunks with updates
        ts2, _ = stage2.run_chunk(ts2)
        ts1 = [sf0.run_chunk(t)[0] for t in ts1]
    assert int(_host(ts2.updates)[0]) == 2
    for i in (0, 1):
        for a, b in zip(
            jax.tree_util.tree_leaves(_slot(_host(ts2.params), i)), jax.tree_util.tree_leaves(_host(ts1[i].params))
        ):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    ev_keys = [jax.random.PRNGKey(11), jax.random.PRNGKey(12)]
    together = stage2.evaluate(ts2, jnp.stack(ev_keys), 0)
    alone = [sf0.evaluate(ts1[i], ev_keys[i], 0) for i in (0, 1)]
    np.testing.assert_array_equal(together["episodes"], [a["episodes"] for a in alone])
    np.testing.assert_allclose(together["reward_mean"], [a["reward_mean"] for a in alone], rtol=1e-5)
    with pytest.raises(ValueError, match=r"one key per seed \(\[2, 2\]\)"):
        stage2.init(jnp.stack(keys + keys[:1]))
    with pytest.raises(ValueError, match="num_seeds=1"):
        sf0.init(jnp.stack(keys))
    with pytest.raises(ValueError, match="not a mix"):
        stage2.evaluate_tasks(ts2, [jnp.stack(ev_keys), ev_keys[0]], [0, 0])


# ---------------------------------------------------------------------------------- supervised
def test_supervised_matched_updates(env):
    agent = AgentConfig(
        kind="supervised", lr=3e-3, batch_size=16, learning_starts=8, update_every=4, supervised_samples=64
    )
    run = RunConfig(num_envs=4, chunk_steps=16)
    stage = trainer.make_stage(agent, NET, run, env, 0)
    obs, labels = stage.dataset
    assert obs.shape == (64,) + env.observation_shape and labels.shape == (64,)
    assert set(np.unique(labels).tolist()) <= {0, 1, 2, 3}
    ts = stage.init(jax.random.PRNGKey(6))
    assert ts.replay is None and ts.env_state is None and ts.target_params is None
    metrics = []
    for i in range(1, 11):
        ts, m = stage.run_chunk(ts)
        metrics.append(_host(m))
        # env-step equivalents: update u <-> env step learning_starts + update_every * u
        assert int(m["env_steps"]) == 16 * i == stage.env_steps(ts)
        assert int(m["updates"]) == (16 * i - agent.learning_starts) // agent.update_every
    assert metrics[-1]["ce"] < metrics[0]["ce"]
    assert 0.0 <= metrics[-1]["accuracy"] <= 1.0


# ------------------------------------------------------------------------------------ learning
# Found by sweeping seeds on this maze (16x16 RGB, 4 frames, 20-step episodes). A 16-sample batch
# with an update every env step learns as fast per env step as 32 and halves the cost of the
# conv gradients (slow inside XLA:CPU loops, see trainer.py). gamma 0.8 shortens the horizon of a
# 1-4 step maze; double-DQN style a* selection for both learners.
LEARN = dict(
    lr=1e-3,
    batch_size=16,
    gamma=0.8,
    target_update_every=50,
    update_every=1,
    learning_starts=500,
    replay_capacity=10000,
    eps_decay_steps=2500,
    eps_end=0.1,
    double_dqn=True,
    max_tasks=1,
)
LEARN_RUN = RunConfig(num_envs=16, chunk_steps=512)


# The GPU default's precision and layers (bf16 compute, GEMM convolutions, deconvolutions) must
# learn as well as the fp32 reference: "no loss in learning" from the speed-ups.
NET_FAST = dataclasses.replace(NET, dtype="bfloat16", conv_impl="matmul", decoder_upsample="deconv")


@pytest.mark.learning
@pytest.mark.parametrize(
    "kind,net,mu",
    [
        ("sf_rl", NET, "float32"),
        # the paper's form learns the maze too; its run is the longest: -m slow
        pytest.param("sf_rl_paper", NET, "float32", marks=pytest.mark.slow),
        ("dqn", NET, "float32"),
        # the reduced-precision runs: -m slow
        pytest.param("sf_rl", NET_FAST, "float32", marks=pytest.mark.slow),
        pytest.param("sf_rl", NET_FAST, "bfloat16", marks=pytest.mark.slow),
        pytest.param("sf_rl", NET_FAST, "bfloat16-sr", marks=pytest.mark.slow),
    ],
    ids=["sf_rl", "sf_rl_paper", "dqn", "sf_rl-bf16-matmul", "sf_rl-bf16-matmul-mu16", "sf_rl-bf16-matmul-mu16-sr"],
)
def test_learns_tiny_maze_close_to_astar(env, kind, net, mu):
    """The greedy policy reaches the A* return within 0.1 (the paper's Table 1: SF-RL 0.765 and
    DQN 0.791 vs A* 0.814 on Map1) within 6000 env steps.

    Tested after every chunk from 1024 env steps on (the 524 updates after learning starts); the test
    stops at the first pass. SF-RL's greedy return still swings between chunks this early (measured
    over seeds 3, 5, 6: 0.19-0.90 between 2560 and 5120 steps, every seed above A* - 0.1 at some
    chunk by 3584), DQN's less; with key 0 (2026-12-25) both first pass at 1024, SF-RL again from
    2048 to 3072 and from 4608 on, DQN at every chunk from 2048 on but 3584.
    ``mu``: agent.adam_mu_dtype (bfloat16: Adam's μ stored in bf16, the +mu16 bench variant; -sr:
    rounded stochastically, agent.adam_mu_rounding, the +sr one).
    """
    opt = astar.mean_optimal_steps(env.layout)  # exact A* expectation over the starts: 0.92
    dtype, _, sr = mu.partition("-")
    form = SF_RL_PAPER if kind == "sf_rl_paper" else {}  # agent=sf_rl_paper: the paper's text
    kind = kind.removesuffix("_paper")
    mu_rounding = "stochastic" if sr else "nearest"
    agent = AgentConfig(kind=kind, adam_mu_dtype=dtype, adam_mu_rounding=mu_rounding, **LEARN, **form)
    with run_heavy():  # the chunk runs thousands of updates: -O1 (tiers.py)
        stage = trainer.make_stage(agent, net, LEARN_RUN, env, 0)
    ts = stage.init(jax.random.PRNGKey(0))
    rows = []
    while stage.env_steps(ts) < 6000:
        ts, m = stage.run_chunk(ts)
        if stage.env_steps(ts) < 1024:
            continue
        row = stage.final_test(ts, 0)  # greedy, 50 starts from run.test_seed
        rows.append((stage.env_steps(ts), row["successes"], round(row["reward_mean"], 3)))
        if row["successes"] >= 48 and row["reward_mean"] >= opt.reward_mean - 0.1:
            break
    else:
        pytest.fail(f"{kind} did not reach A* {opt.reward_mean:.3f} - 0.1: (env steps, successes, return) = {rows}")


@pytest.mark.parametrize("clip", [0.0, 1.0, 1e6])
def test_grad_stats_say_when_the_clip_scales_the_step(clip):
    """``{name}_grad_norm`` is optax's global norm of the gradient; ``{name}_clipped`` is 1 exactly
    where optax's clip_by_global_norm changes the gradient (0 without a clip)."""
    import optax

    from sfjax.agent import update as U

    g = {"a": jnp.full((3, 4), 0.25), "b": {"c": jnp.arange(5.0, dtype=jnp.bfloat16)}}  # norm 5.74
    out = U.grad_stats("sf", g, clip)
    np.testing.assert_allclose(float(out["sf_grad_norm"]), float(optax.tree.norm(g)), rtol=1e-6)
    changed = clip > 0 and not np.allclose(optax.clip_by_global_norm(clip).update(g, None)[0]["a"], g["a"])
    assert float(out["sf_clipped"]) == float(changed) and set(out) == {"sf_grad_norm", "sf_clipped"}
