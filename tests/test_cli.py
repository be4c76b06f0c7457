"""The Hydra CLI (sfjax.train), the run directory and resume, against a fake trainer.

``FakeStage`` is a deterministic toy that keeps the trainer contract (docs/DESIGN.md): a pytree
TrainState, a jitted chunk, evaluate / final_test / env_steps. Most tests also replace the env
factory and the A* test by stubs (``stub_env``), so they compile nothing heavy. One test runs the
real trainer, env and A* end to end, with a resume (minutes on a CPU; SFJAX_SKIP_SLOW=1 skips it).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from sfjax import report, runlog, train
from sfjax.cli import compose as cli, loop as cli_loop, memory, resume
from sfjax.agent import config as C
from sfjax.mazes import env as env_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = [
    "preset=cpu",
    "run.steps_per_stage=2000",
    "run.chunk_steps=250",
    "run.eval_every=500",
    "checkpoint.every_chunks=2",
    "log.progress=false",
]


# ---- the fake trainer -----------------------------------------------------------------------


class Crash(RuntimeError):
    """Raised by FakeStage.run_chunk after CRASH['after'] chunks: a killed job."""


CRASH = {"after": None, "calls": 0, "signal_at": None}


def crash_check():
    CRASH["calls"] += 1
    if CRASH["after"] is not None and CRASH["calls"] > CRASH["after"]:
        raise Crash(f"crash in chunk call {CRASH['calls']}")
    if CRASH["signal_at"] is not None and CRASH["calls"] == CRASH["signal_at"]:
        os.kill(os.getpid(), signal.SIGTERM)  # as `timeout -s TERM` would, while a chunk runs


class FakeStage:
    def __init__(self, agent, net, run, env, k, old_envs):
        assert len(old_envs) == k
        self.run, self.k = run, k
        self.transfer = agent.transfer if k > 0 else "none"
        self._chunk = jax.jit(self._chunk_impl)

    def init(self, rng, prev):
        if self.transfer != "none" and prev is None:  # as the real trainer: transfer needs prev
            raise ValueError("transfer stage needs prev")
        rng = jnp.asarray(rng)
        rng = rng[0] if rng.ndim == 2 else rng  # [S] keys with vmapped seeds: the fake is one state
        w = jax.random.normal(rng, (4,)) if self.transfer == "none" else prev["w"] + 0.5
        return {"w": w, "rng": rng, "steps": jnp.zeros((), jnp.int32), "empty": jnp.zeros((2, 0))}

    def _chunk_impl(self, ts):
        rng, k = jax.random.split(ts["rng"])
        w = 0.8 * ts["w"] + 0.2 * jax.random.normal(k, (4,))
        steps = ts["steps"] + self.run.chunk_steps
        return {**ts, "w": w, "rng": rng, "steps": steps}, {
            "loss": jnp.sum(w**2),
            "updates": steps // 4,
            "q_mean": jnp.mean(w),
        }

    def run_chunk(self, ts):
        crash_check()
        return self._chunk(ts)

    def evaluate(self, ts, rng, task):
        rng = jnp.asarray(rng)
        x = jax.random.normal(rng[0] if rng.ndim == 2 else rng, (8,)) * 0.2 + jnp.tanh(ts["w"].sum()) - 0.1 * task
        out = {
            "reward_mean": float(x.mean()),
            "reward_std": float(x.std()),
            "episodes": 8,
            "success_rate": float((x > 0).mean()),
        }
        if self.run.num_seeds > 1:  # the real trainer's form: numpy arrays [S]
            out = {k: np.asarray([v + 0.01 * i for i in range(self.run.num_seeds)]) for k, v in out.items()}
        return out

    def final_test(self, ts, task):
        rows = []
        for s in range(self.run.num_seeds):  # with seeds: a list, one summary per seed
            n = self.run.final_test_episodes
            x = (
                jax.random.normal(jax.random.PRNGKey(self.run.test_seed), (n,)) * 0.1
                + jnp.tanh(ts["w"].sum())
                - 0.1 * task
            )
            steps = np.round(10 + 5 * np.abs(np.asarray(x))) + s
            rows.append(
                dict(
                    successes=int((x > -0.5).sum()),
                    episodes=n,
                    reward_mean=float(x.mean()),
                    reward_std=float(x.std()),
                    steps_mean=float(steps.mean()),
                    steps_std=float(steps.std()),
                    collisions_mean=0.0,
                )
            )
        return rows[0] if self.run.num_seeds == 1 else rows

    def env_steps(self, ts):
        return int(ts["steps"])


def make_fake_stage(agent, net, run, env, k, old_envs):
    return FakeStage(agent, net, run, env, k, old_envs)


ASTAR = dict(
    successes=4, episodes=4, reward_mean=0.8, reward_std=0.1, steps_mean=6.0, steps_std=2.0, collisions_mean=0.0
)


def _stub_env(source, overrides):
    return types.SimpleNamespace(source=source, overrides=overrides)


def _stub_astar(env, test_seed, episodes):
    return {**ASTAR, "episodes": episodes, "successes": episodes}


if os.environ.get("SFJAX_TEST_STUB_ENV"):  # a subprocess (multirun test) that imports this as its trainer
    cli_loop.make_env, cli_loop.astar_test = _stub_env, _stub_astar


@pytest.fixture
def stub_env(monkeypatch):
    monkeypatch.setattr(cli_loop, "make_env", _stub_env)
    monkeypatch.setattr(cli_loop, "astar_test", _stub_astar)
    CRASH.update(after=None, calls=0, signal_at=None)
    yield
    CRASH.update(after=None, calls=0, signal_at=None)


def fake_run(run_dir, overrides, crash_after=None, signal_at=None, **kw):
    CRASH.update(after=crash_after, calls=0, signal_at=signal_at)
    cfg = cli.compose(overrides)
    return train.run(cfg, make_stage=kw.get("make_stage", make_fake_stage), run_dir=run_dir)


# ---- configs ----------------------------------------------------------------------------------


def test_defaults_come_from_the_dataclasses_and_env_lists_config_keys():
    cfg = cli.compose(["task=map1"])
    for section, cls in list(cli.SECTIONS.items()):
        node = cli._plain(cfg[section])
        assert list(node) == [f.name for f in dataclasses.fields(cls)] + (
            list(cli.TASK_EXTRA) if section == "task" else []
        )
        made = cls(
            **{
                k: tuple(v) if isinstance(v, list) else v
                for k, v in node.items()
                if k in {f.name for f in dataclasses.fields(cls)}
            }
        )
        assert made == cls(), section  # configs/config.yaml and task/map1 repeat no default differently
    with open(os.path.join(cli.CONFIG_DIR, "env", "default.yaml")) as f:
        env = yaml.safe_load(f)
    assert list(env) == env_lib.config_keys(), "regenerate configs/env/default.yaml from config_keys()"
    assert all(v is None for v in env.values())


def _compose_pairs(pairs):
    for task, agent in pairs:
        s = cli.build(cli.compose([f"task={task}", f"agent={agent}"]))
        assert s.method in report.METHODS or agent in ("sf_rl_omega", "sf_rl_omega_psi"), (task, agent)
        assert len(s.maps) == len(s.env_overrides) >= 1


@pytest.mark.slow  # every task with every agent
def test_every_task_composes_with_every_agent():
    _compose_pairs([(t, a) for t in cli.group_options("task") for a in cli.group_options("agent")])


def test_every_task_and_agent_composes_and_validates():
    tasks, agents = cli.group_options("task"), cli.group_options("agent")
    assert {
        "map1",
        "map2",
        "map3",
        "map4",
        "map5",
        "map6",
        "map7",
        "map1_to_map2",
        "map3_to_map4",
        "map5_to_map6",
        "map1_new_goal",
        "tiny",
    } <= set(tasks)
    assert set(agents) == {
        "sf_rl",
        "sf_rl_transfer",
        "sf_rl_paper",
        "sf_rl_transfer_paper",
        "sf_rl_omega",
        "sf_rl_omega_psi",
        "dqn",
        "dqn_finetune",
        "dqn_fixfeature",
        "supervised",
    }
    # a task sets the maps and env, an agent the agent: every task with a scratch and a transfer
    # agent, every agent on a one-map and a transfer task (the full product: -m slow's twin below)
    pairs = {(t, a) for t in tasks for a in ("dqn", "sf_rl_transfer")} | {
        (t, a) for t in ("map1", "map5_to_map6") for a in agents
    }
    _compose_pairs(sorted(pairs))
    for task in tasks:
        cli.build(cli.compose([f"task={task}", "preset=cpu"]))
    s = cli.build(cli.compose(["task=map5_to_map6", "agent=sf_rl_transfer", "seed=3"]))
    assert s.maps == ("map5", "map6") and s.run.seed == 3 and s.agent.transfer == "sf_transfer"
    assert s.env_overrides == ({"obs": "depth"}, {"obs": "depth", "depth_noise": "kinect", "image_bank": 100})
    assert s.agent.lr == 5e-5 and s.agent.learning_starts == 10000
    assert cli.build(cli.compose(["task=map5", "agent=supervised"])).agent.lr == 2.5e-4
    assert cli.build(cli.compose(["agent=supervised"])).agent.lr == 2.5e-4
    # preset=gpu_fast: the update's fast form (configs/preset/gpu_fast.yaml), the paper network kept
    s = cli.build(cli.compose(["task=map3_to_map4", "agent=sf_rl_transfer", "preset=gpu_fast"]))
    assert (s.net.conv_impl, s.net.kernel_layout, s.agent.adam_mu_dtype, s.agent.adam_mu_rounding) == (
        "chain",
        "gemm",
        "bfloat16",
        "stochastic",
    )
    assert s.net == dataclasses.replace(
        cli.build(cli.compose(["task=map3_to_map4"])).net, conv_impl="chain", kernel_layout="gemm"
    )
    s = cli.build(cli.compose(["preset=cpu", "env.obs=rgb", "run.steps_per_stage=1e4"]))
    assert s.env_overrides[0] == {"image_size": 32, "obs": "rgb"} and s.net.dtype == "float32"
    assert s.run.steps_per_stage == 10000 and isinstance(s.run.steps_per_stage, int)


@pytest.mark.parametrize(
    "overrides, says",
    [
        (["task=mapx"], ["unknown task 'mapx'", "valid tasks: heldout1, map1, map1_new_goal, map1_to_map2"]),
        (["agent=dqn_fancy"], ["unknown agent 'dqn_fancy'", "sf_rl_transfer"]),
        (["agent.lrr=1e-4"], ["unknown key 'agent.lrr'", "valid keys of agent: kind, transfer, lr,"]),
        (["+agent.lrr=1e-4"], ["unknown key 'agent.lrr'"]),
        (["network.widths=[1]"], ["unknown key 'network.widths'", "conv_features"]),
        (["sed=3"], ["unknown key 'sed'", "valid top-level keys: seed,"]),
        (["agent.kind=foo"], ["agent.kind='foo' is not one of sf_rl, dqn, supervised"]),
        (["agent=dqn", "agent.transfer=sf_transfer"], ["not valid for agent 'dqn'", "finetune, fix_features"]),
        (["agent.lr=fast"], ["agent.lr='fast': expected a number"]),
        (["agent.nope=1"], ["unknown key 'agent.nope'; valid keys of agent: kind,"]),
        (["run.steps_per_stage=2.5"], ["run.steps_per_stage=2.5: expected an integer"]),
        (["network.conv_features=[a,2,3]"], ["network.conv_features[0]='a': expected an integer"]),
        (["log.plots=maybe"], ["log.plots='maybe': expected true or false"]),
        (["run.num_envs=0"], ["run.num_envs must be >= 1"]),
        (["env.obss=rgb"], ["unknown env key 'env.obss'", "image_size, obs,"]),
        (["env.obs=sonar"], ["obs='sonar' is not one of gray, rgb, depth"]),
        (["task.env_overrides={fov: 3}"], ["unknown env key task.env_overrides.fov"]),
        (["task.stages=[map1,map9]"], ["unknown layout 'map9'", "map1, map1_goal2, map2"]),
        (["seed=12345"], ["run.test_seed=12345"]),
        (["run.chunk_steps=3000"], ["multiple of run.chunk_steps"]),
        (["seed=0,1"], ["is a sweep: add -m"]),
        (["shard=0/2"], ["shard= was removed", "hydra/launcher=submitit_slurm"]),
        (["preset=gpu"], ["unknown preset 'gpu'; valid presets: cpu, gpu_fast"]),
        (["env.image_size=48"], ["not divisible by 2^5"]),
        (["network.kernel_layout=ohwi"], ["network.kernel_layout='ohwi' is not one of hwio, gemm"]),
        (
            ["agent.adam_mu_rounding=stochastic"],
            ["agent.adam_mu_rounding=stochastic needs agent.adam_mu_dtype=bfloat16"],
        ),
        (["agent.adam_mu_rounding=up"], ["agent.adam_mu_rounding='up' is not one of nearest, stochastic"]),
        (
            ["network.kernel_layout=gemm", "network.conv_impl=xla"],
            ["kernel_layout=gemm needs network.conv_impl in matmul, implicit"],
        ),
        (["agent.goal_samples=-1"], ["agent.goal_samples must be >= 0, got -1"]),
        (["agent.lr=-1"], ["agent.lr: -1.0 is out of range (valid: a finite number > 0)"]),
        (["agent.lr=nan"], ["agent.lr: nan is not finite (valid: a finite number > 0)"]),
        (["agent.gamma=0"], ["agent.gamma: 0.0 is out of range (valid: a finite number in (0, 1])"]),
        (["agent.gamma=1.5"], ["agent.gamma: 1.5 is out of range (valid: a finite number in (0, 1])"]),
        (["agent.batch_size=0"], ["agent.batch_size: 0 is out of range (valid: an integer >= 1)"]),
        (["agent.grad_clip=-1"], ["agent.grad_clip: -1.0 is out of range (valid: a finite number >= 0)"]),
        (["agent.eps_start=1.5"], ["agent.eps_start: 1.5 is out of range (valid: a finite number in [0, 1])"]),
        (["agent.eps_eval=-0.1"], ["agent.eps_eval: -0.1 is out of range (valid: a finite number in [0, 1])"]),
        (["agent.target_update_every=0"], ["agent.target_update_every: 0 is out of range (valid: an integer >= 1)"]),
        (["env.step_limit=2.5"], ["env config: step_limit: 2.5 is not an integer (valid: an integer >= 1)"]),
        (
            ["env.wall_height=-3"],
            ["stage 0 (map1): env config: wall_height: -3 is out of range (valid: a finite number > 0)"],
        ),
        (
            ["agent.sf_q_weight=1", "agent.fused_update=false"],
            ["agent.sf_q_weight=1.0 is a term of SF-RL's fused update", "fused_update=False"],
        ),
        (
            ["agent=dqn", "agent.goal_samples=16"],
            ["agent.goal_samples=16 adds goal arrivals to SF-RL's reward data", "kind='dqn'"],
        ),
        (
            ["agent.goal_transitions=8", "agent.old_head_data=own"],
            ["agent.goal_transitions adds to the current task's D_T", "old_head_data=current"],
        ),
    ],
)
def test_bad_overrides_are_refused_with_the_valid_choices(overrides, says):
    with pytest.raises(cli.ConfigError) as e:
        cli.check_overrides(overrides)
    for s in says:
        assert s in str(e.value)


def test_resume_of_a_missing_directory_is_refused_creating_nothing(tmp_path):
    typo = tmp_path / "typo" / "path"
    with pytest.raises(cli.ConfigError) as e:
        cli.check_overrides([f"resume={typo}"])  # what the command line checks before Hydra's app
    assert str(e.value).startswith(f"resume='{typo}': no such run directory (valid: false, true, auto or the path")
    assert not (tmp_path / "typo").exists()


def test_a_saved_config_may_name_a_removed_option_with_the_kept_behaviour():
    """cli.compose.RETIRED: a run's config.yaml written before an option was removed still builds
    (resume, sfjax.pose) where it names the behaviour kept, and is refused where it asks for another."""
    saved = cli.train_config(cli.compose([]))
    for section, keys in cli.RETIRED.items():
        if not isinstance(keys, dict):  # a top-level key (shard: tests/test_sweep.py)
            continue
        for key, kept in keys.items():
            old = {**saved, section: {**saved[section], key: kept}}
            assert cli.build(cli.drop_retired(old)) == cli.build(saved)
            with pytest.raises(cli.ConfigError, match=f"{section}.{key}=.*this option was removed"):
                cli.drop_retired({**saved, section: {**saved[section], key: "something else"}})
    # a run of the removed reward-on-leaving pairing is refused, naming the pairing kept
    with pytest.raises(cli.ConfigError, match="agent.sf_reward_pairing='leaving'.*only with 'arrival'"):
        cli.drop_retired({**saved, "agent": {**saved["agent"], "sf_reward_pairing": "leaving"}})


def test_a_bad_sweep_value_fails_before_the_first_job():
    with pytest.raises(cli.ConfigError, match="unknown layout 'map9'"):
        cli.check_overrides(["task.stages=[map1],[map9]", "seed=0,1"], multirun=True)
    cli.check_overrides(["agent=sf_rl,dqn", "seed=range(0,3)"], multirun=True)


def test_cli_error_is_one_paragraph_and_exit_code_2():
    p = subprocess.run(
        [sys.executable, "-m", "sfjax.train", "task=mapx", "agent=sf_rl"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 2
    err = [line for line in p.stderr.splitlines() if "warp" not in line]  # mujoco's import notice
    assert err == [
        e for e in err if e.startswith("sfjax.train: error: unknown task 'mapx'; valid tasks: heldout1, map1,")
    ]
    assert len(err) == 1 and "Traceback" not in p.stderr


def test_stage_steps_runs_each_stage_to_its_own_length(tmp_path, stub_env):
    fake_run(tmp_path, ["task=map1_to_map2", "agent=sf_rl_transfer", "run.stage_steps=[1000,1500]"] + TINY)
    train_rows = [r for r in runlog.read_rows(tmp_path / "metrics.jsonl") if r["event"] == "train"]
    assert [r["env_steps"] for r in train_rows if r["stage"] == 0] == list(range(250, 1001, 250))
    assert [r["env_steps"] for r in train_rows if r["stage"] == 1] == list(range(250, 1501, 250))
    assert train_rows[-1]["total_env_steps"] == 2500
    s = cli.build(cli.compose(["task=map1_to_map2", "run.stage_steps=[1e3,2000]"] + TINY))
    assert s.run.stage_steps == (1000, 2000) and [C.steps_of_stage(s.run, k) for k in (0, 1)] == [1000, 2000]
    assert C.steps_of_stage(cli.build(cli.compose(TINY)).run, 0) == 2000  # null: steps_per_stage


@pytest.mark.parametrize(
    "value, message",
    [
        ("[1000]", "run.stage_steps=[1000] has 1 entries, but task 'map1_to_map2' has 2 stages (map1, map2)"),
        ("[1000,1100]", "run.stage_steps[1]=1100 must be a multiple of run.chunk_steps=250"),
        ("[1000,0]", "run.stage_steps[1] must be >= 1"),
        ("1000", "run.stage_steps=1000: expected a list of integers"),
    ],
)
def test_stage_steps_refused_before_any_compile(value, message):
    with pytest.raises(cli.ConfigError, match=re.escape(message)):
        cli.build(cli.compose(["task=map1_to_map2", f"run.stage_steps={value}"] + TINY))


# ---- the run directory ------------------------------------------------------------------------


def test_run_directory_contents(tmp_path, stub_env):
    rows = fake_run(tmp_path, ["task=map1_to_map2", "agent=sf_rl_transfer", "seed=3"] + TINY)
    files = set(os.listdir(tmp_path))
    assert {
        "config.yaml",
        "metrics.jsonl",
        "results.json",
        "checkpoints",
        "tb",
        "curves_stage0_map1.png",
        "curves_stage1_map2.png",
    } <= files
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "tb"))
    saved = yaml.safe_load(open(tmp_path / "config.yaml"))
    assert saved["task"]["name"] == "map1_to_map2" and saved["seed"] == 3 and saved["method"] == "sf_rl_transfer"

    metrics = runlog.read_rows(tmp_path / "metrics.jsonl")
    train_rows = [r for r in metrics if r["event"] == "train"]
    assert len(train_rows) == 2 * 8 and [r["env_steps"] for r in train_rows[:8]] == list(range(250, 2001, 250))
    assert train_rows[-1]["total_env_steps"] == 4000 and train_rows[-1]["updates"] == 500
    for r in train_rows:
        assert {"stage", "map", "env_steps", "total_env_steps", "updates", "wall_time", "loss", "q_mean"} <= set(r)
    evals = [r for r in metrics if r["event"] == "eval"]
    # stage 0 tests map1 at 0, 500, ..., 2000; stage 1 tests map1 and map2
    assert [(r["stage"], r["task_map"], r["env_steps"]) for r in evals][:5] == [
        (0, "map1", s) for s in range(0, 2001, 500)
    ]
    assert len(evals) == 5 + 2 * 5 and {r["task_map"] for r in evals if r["stage"] == 1} == {"map1", "map2"}

    results = json.load(open(tmp_path / "results.json"))
    assert results == rows
    for r in results:
        assert list(r) == list(report.TABLE1_KEYS)
        assert r["method"] in report.METHODS and r["seed"] == 3
    assert [(r["method"], r["test_map"], r["pretrain_map"], r["transfer_map"]) for r in results] == [
        ("astar", "map1", None, None),
        ("sf_rl_transfer", "map1", "map1", None),
        ("astar", "map2", None, None),
        ("sf_rl_transfer", "map1", "map1", "map2"),
        ("sf_rl_transfer", "map2", "map1", "map2"),
    ]
    assert all(r["episodes"] == 50 for r in results)  # preset=cpu keeps the paper's 50 test starts

    ckpts = sorted(int(d) for d in os.listdir(tmp_path / "checkpoints") if d.isdigit())
    assert len(ckpts) == 2  # checkpoint.keep
    assert ckpts[-1] == 2 * (8 + 1)  # position: every chunk and every stage end


class FakeSFStage(FakeStage):
    """As FakeStage, with the SF-RL old-task equations: Eq. 9 solves one episode less."""

    learner = types.SimpleNamespace(eq=8)

    def old_task_eqs(self, task):
        return (8, 9) if self.transfer == "sf_transfer" and task < self.k else ()

    def final_test(self, ts, task, eq=None):
        row = super().final_test(ts, task)
        row = {**row, "successes": row["successes"] - 2 * ts.get("eps", 0)}  # at ε: two episodes fewer
        return {**row, "successes": row["successes"] - 1} if eq == 9 else row

    def with_test_eps(self, ts, eps):
        return {**ts, "eps": 1}


def test_old_tasks_are_also_tested_with_the_other_equation(tmp_path, stub_env):
    run_dir = tmp_path / "sweep" / "run"
    results = fake_run(
        run_dir, ["task=map1_to_map2", "agent=sf_rl_transfer"] + TINY, make_stage=lambda *a: FakeSFStage(*a)
    )
    assert len(results) == 5  # Table 1 rows as without it
    rows = runlog.read_rows(run_dir / "metrics.jsonl")
    main = [r for r in rows if r["event"] == "final_test" and r["stage"] == 1]
    other = [r for r in rows if r["event"] == "final_test_other_eq"]
    assert [(r["task"], r.get("old_task_eq")) for r in main] == [(0, 8), (1, None)]
    assert [(r["stage"], r["task"], r["old_task_eq"]) for r in other] == [(1, 0, 9)]
    assert other[0]["successes"] == main[0]["successes"] - 1
    # run.final_test_eps (0.05 by default): every final test again at that ε, the configured equation
    eps = [r for r in rows if r["event"] == "final_test_eps"]
    assert [(r["stage"], r["task"], r["eps_eval"], r.get("old_task_eq")) for r in eps] == [
        (0, 0, 0.05, None),
        (1, 0, 0.05, 8),
        (1, 1, 0.05, None),
    ]
    assert [r["successes"] for r in eps if r["stage"] == 1] == [r["successes"] - 2 for r in main]
    assert report.main([str(tmp_path / "sweep")]) == 0
    table = open(tmp_path / "sweep" / "table1.md").read()
    assert "| map1 | sf_rl_transfer (Eq. 9) | map1 / map2 |" in table
    assert "| map1 | sf_rl_transfer (ε = 0.05, Eq. 8) | map1 / map2 |" in table
    assert "| map2 | sf_rl_transfer (ε = 0.05) | map1 / map2 |" in table


def test_report_table1_combines_roots_and_writes_nothing_else(tmp_path, stub_env):
    """`--table1 OUT ROOT...`: the rows of every ROOT in one file (one A* row per map), and no
    file under the ROOTs is written (they may be published runs of another day)."""
    fake_run(tmp_path / "a" / "dqn", ["task=map1_to_map2", "agent=dqn"] + TINY)
    fake_run(tmp_path / "b" / "sf", ["task=map1", "agent=sf_rl"] + TINY)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    out = tmp_path / "t1.json"
    assert report.main(["--table1", str(out), str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file() and p.name[:3] != "t1."} == before
    rows = json.load(open(out))
    assert [(r["method"], r["test_map"]) for r in rows] == [
        ("astar", "map1"),
        ("dqn", "map1"),
        ("astar", "map2"),
        ("dqn", "map2"),
        ("sf_rl", "map1"),
    ]
    assert all(list(r) == list(report.TABLE1_KEYS) for r in rows)
    assert "| map1 | sf_rl | map1 / - |" in open(tmp_path / "t1.md").read()
    assert report.main(["--table1", str(tmp_path / "t1.txt"), str(tmp_path / "a")]) == 2  # not .json
    assert report.main(["--table1", str(out), str(tmp_path / "none")]) == 2  # no run there


def test_report_fig4_combines_roots_into_one_map_panel(tmp_path, stub_env):
    """`--fig4 OUT ROOT...`: one Fig. 4 panel per map over the runs of every ROOT (a transfer
    stage on Map2 beside a from-scratch run on Map2 of another ROOT), its steps_to_astar in OUT,
    and no file under the ROOTs written."""
    fake_run(tmp_path / "a" / "sft", ["task=map1_to_map2", "agent=sf_rl_transfer"] + TINY)
    fake_run(tmp_path / "b" / "dqn", ["task=map2", "agent=dqn"] + TINY)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    out = tmp_path / "fig"
    assert report.main(["--fig4", str(out), str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file() and out not in p.parents} == before
    assert sorted(p.name for p in out.iterdir()) == [
        "fig4_map1.png",
        "fig4_map2.png",
        "steps_to_astar.json",
        "steps_to_astar.md",
    ]
    from PIL import Image

    with Image.open(out / "fig4_map2.png") as im:  # media.save_png: a palette of at most 256 colours
        assert im.mode == "P" and im.size[0] > 500 and len(im.getcolors(256)) > 8
    reach = json.load(open(out / "steps_to_astar.json"))
    assert sorted((r["map"], r["method"]) for r in reach) == [
        ("map1", "sf_rl"),
        ("map2", "dqn"),
        ("map2", "sf_rl_transfer"),
    ]
    assert report.main(["--fig4", str(out)]) == 2  # no ROOT
    assert report.main(["--fig4", str(out), str(tmp_path / "none")]) == 2  # no run there


def test_report_compare_tables_runs_against_the_first(tmp_path, stub_env, capsys):
    """`--compare RUN...`: one row a run, its config keys that differ from the first run's, its
    final test (from metrics.jsonl, as results.json has it) and its periodic tests; nothing written."""
    a, b = tmp_path / "a", tmp_path / "b"
    ra = fake_run(a, ["task=map1", "run.num_seeds=3"] + TINY)
    rb = fake_run(b, ["task=map1", "run.num_seeds=3", "seed=7", "network.conv_impl=implicit"] + TINY)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    assert report.main(["--compare", str(a), str(b), "--at", "500,2000"]) == 0
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()} == before
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("| ")]
    assert lines[0].split(" | ")[2:7] == ["final", "final rate [95% CI]", "t vs first", "p", "500"]
    row_a, row_b = lines[1], lines[2]
    assert "(reference)" in row_a and "| network.conv_impl=implicit, run.seed=7, seed=7 |" in row_b
    rates = []
    for row, res in ((row_a, ra), (row_b, rb)):
        tests = [r for r in res if r["method"] == "sf_rl"]
        succ = f"{sum(r['successes'] for r in tests)}/{sum(r['episodes'] for r in tests)}"
        assert succ + " (" + ", ".join(str(r["successes"]) for r in tests) + ")" in row
        rates.append([r["successes"] / r["episodes"] for r in tests])
        mu, lo, hi = report.mean_ci(rates[-1])
        assert f"| {mu:.3f} [{lo:.3f}, {hi:.3f}] |" in row
    w = report.welch(rates[1], rates[0])
    assert (f"| {w[0]:+.1f} | {w[1]:.2g} |" if w is not None else "| - | - |") in row_b
    assert row_a.split(" | ")[4:6] == ["-", "-"]  # the reference has no t against itself
    ev = [r for r in runlog.read_rows(b / "metrics.jsonl") if r["event"] == "eval" and r["env_steps"] == 2000]
    assert f"| {np.mean(ev[0]['success_rate']):.2f} |" in row_b
    assert report.main(["--compare", str(a), str(b), "--stage", "1"]) == 2  # map1 has one stage
    assert report.main(["--compare", str(a), str(tmp_path)]) == 2  # not a run dir
    assert report.welch_t([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 0.0
    assert report.welch_t([0.6, 0.7], [0.2, 0.3]) == pytest.approx(0.4 / math.sqrt(0.005 / 2 + 0.005 / 2))
    assert report.welch_t([1.0], [0.0, 1.0]) is None


def test_report_compare_pools_runs_of_other_seeds(tmp_path, stub_env, capsys):
    """`--compare A + A2 B`: runs of one config on other seeds as one row (their seeds' finals
    together, Welch's t over all of them); pooling runs that differ in more than the seeds, or a
    '+' without a run on both sides, is refused."""
    a, a2, b = tmp_path / "a", tmp_path / "a2", tmp_path / "b"
    ra = fake_run(a, ["task=map1", "run.num_seeds=2"] + TINY)
    ra2 = fake_run(a2, ["task=map1", "run.num_seeds=3", "seed=5"] + TINY)
    rb = fake_run(b, ["task=map1", "run.num_seeds=2", "network.conv_impl=implicit"] + TINY)
    assert report.main(["--compare", str(a), "+", str(a2), str(b), "--at", "2000"]) == 0
    lines = [l for l in capsys.readouterr().out.splitlines() if l.startswith("| ")]
    row_a, row_b = lines[1], lines[2]
    fin = lambda res: [(r["successes"], r["episodes"]) for r in res if r["method"] == "sf_rl"]
    assert f"{a} + {a2}" in row_a and "(reference)" in row_a
    pooled = fin(ra) + fin(ra2)
    assert len(pooled) == 5
    assert (
        f"| {sum(n for n, _ in pooled)}/{sum(e for _, e in pooled)} ({', '.join(str(n) for n, _ in pooled)}) |"
    ) in row_a
    assert "| network.conv_impl=implicit |" in row_b  # the seed keys are left out against a pool
    t = report.welch_t([n / e for n, e in fin(rb)], [n / e for n, e in pooled])
    assert (f"| {t:+.1f} |" if t is not None else "| - |") in row_b
    ev = lambda d: [
        r for r in runlog.read_rows(d / "metrics.jsonl") if r["event"] == "eval" and r["env_steps"] == 2000
    ][0]
    mean = (2 * np.mean(ev(a)["success_rate"]) + 3 * np.mean(ev(a2)["success_rate"])) / 5  # seed-weighted
    assert f"| {mean:.2f} |" in row_a
    assert report.main(["--compare", str(a), "+", str(b)]) == 2
    assert "differ in network.conv_impl" in capsys.readouterr().err
    for bad in (["+", str(a)], [str(a), "+"], [str(a), "+", "+", str(b)]):
        assert report.main(["--compare"] + bad) == 2
        assert "'+' must stand between" in capsys.readouterr().err


def test_report_config_diff_takes_a_missing_key_as_the_code_default():
    """A run written before a setting existed lacks its key: against a run with the default value
    it is no difference (so the two pool), against another value it is one."""
    old = {"agent": {"lr": 2.5e-5}, "network": {"conv_impl": "matmul"}, "seed": 0}
    new = {
        "agent": {"lr": 2.5e-5, "adam_mu_rounding": "nearest"},
        "network": {"conv_impl": "matmul", "conv_features": [32, 64, 64]},
        "seed": 0,
    }
    assert report.config_diff(new, old) == {} and report.config_diff(old, new) == {}
    sr = {"agent": {"lr": 2.5e-5, "adam_mu_rounding": "stochastic"}, "network": {"conv_impl": "matmul"}, "seed": 0}
    assert report.config_diff(sr, old) == {"agent.adam_mu_rounding": "stochastic"}
    assert report.config_diff(old, sr) == {"agent.adam_mu_rounding": "nearest"}
    assert report.config_diff({"x": 1}, {}) == {"x": 1}  # no code default: missing stays a difference
    # a removed option that holds the behaviour kept is no difference; another value is one
    assert report.config_diff({**old, "agent": {**old["agent"], "adam_impl": "optax"}}, old) == {}
    assert report.config_diff({**old, "agent": {**old["agent"], "adam_impl": "fused"}}, old) == {
        "agent.adam_impl": "fused"
    }


def test_reward_axis_leaves_out_only_early_outliers():
    # Random play at -130 before learning starts, curves between -8 and 0.6 after it.
    bottom, top = report._reward_ylim(late_lows=[-6.0, -5.0], lows=[-130.0, -8.0], highs=[0.5, 0.6])
    assert -6.0 > bottom > -10.0 and top > 0.6
    assert report._reward_ylim(late_lows=[-6.0], lows=[-7.0], highs=[0.6]) is None  # nothing far below
    assert report._reward_ylim([], [], []) is None


def test_agents_without_transfer_restart_every_stage(tmp_path, stub_env):
    results = fake_run(tmp_path, ["task=map1_to_map2", "agent=dqn"] + TINY)
    assert [(r["method"], r["test_map"], r["pretrain_map"], r["transfer_map"]) for r in results] == [
        ("astar", "map1", None, None),
        ("dqn", "map1", "map1", None),
        ("astar", "map2", None, None),
        ("dqn", "map2", "map2", None),
    ]
    evals = [r for r in runlog.read_rows(tmp_path / "metrics.jsonl") if r["event"] == "eval"]
    assert {(r["stage"], r["task_map"]) for r in evals} == {(0, "map1"), (1, "map2")}


def test_vmapped_seeds_give_one_row_per_seed(tmp_path, stub_env):
    results = fake_run(tmp_path, ["task=map1", "seed=4", "run.num_seeds=3"] + TINY)
    tests = [r for r in results if r["method"] == "sf_rl"]
    assert [r["seed"] for r in tests] == [4, 5, 6]
    assert [r["steps_mean"] - tests[0]["steps_mean"] for r in tests] == [0, 1, 2]
    ev = [r for r in runlog.read_rows(tmp_path / "metrics.jsonl") if r["event"] == "eval"]
    assert all(isinstance(r["reward_mean"], list) and len(r["reward_mean"]) == 3 for r in ev)
    assert os.path.exists(tmp_path / "curves_stage0_map1.png")
    with pytest.raises(cli.ConfigError, match="includes run.test_seed"):
        cli.build(cli.compose(["seed=12343", "run.num_seeds=3"]))


def test_a_vmapped_seed_gets_the_keys_of_its_one_seed_run():
    """Seed label s names one run: in any sweep its keys (stage init, periodic tests) are those of
    ``seed=s run.num_seeds=1``, so overlapping sweeps share runs and disjoint ones share none."""

    def keys(*overrides):
        loop = cli_loop.Loop(cli.build(cli.compose(["task=map1_to_map2", *overrides])), None, "/nonexistent")
        return [np.asarray(loop.key(*path)) for path in ((0, 0), (0, 1), (1, 1, 20000, 0))]

    sweep = keys("seed=2", "run.num_seeds=3")
    assert all(k.shape == (3, 2) for k in sweep)
    for i in range(3):
        alone = keys(f"seed={2 + i}")
        for k_sweep, k_alone in zip(sweep, alone):
            assert k_alone.shape == (2,)
            np.testing.assert_array_equal(k_sweep[i], k_alone)
    other = keys("seed=3", "run.num_seeds=2")  # seeds 3, 4: the sweep's last two
    for k_sweep, k_other in zip(sweep, other):
        np.testing.assert_array_equal(k_sweep[1:], k_other)
        assert len({tuple(x) for x in k_sweep}) == 3  # and the seeds' keys differ


# ---- resume ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "agent, crash_after",
    [
        ("sf_rl_transfer", 5),  # mid stage 0, one orphaned chunk after the checkpoint at chunk 4
        ("sf_rl_transfer", 8),  # stage 0 done (checkpoint at its end), crash in stage 1's first chunk
        ("sf_rl_transfer", 11),  # mid stage 1: restore needs stage 1's TrainState structure
        ("dqn", 13),
    ],
)
def test_resume_gives_the_rows_of_an_uninterrupted_run(tmp_path, stub_env, agent, crash_after):
    overrides = ["task=map1_to_map2", f"agent={agent}", "seed=1"] + TINY
    straight = fake_run(tmp_path / "a", overrides)
    with pytest.raises(Crash):
        fake_run(tmp_path / "b", overrides, crash_after=crash_after)
    before = runlog.read_rows(tmp_path / "b" / "metrics.jsonl")
    assert not os.path.exists(tmp_path / "b" / "results.json")
    with pytest.raises(cli.ConfigError, match="already holds a run: pass resume=true"):
        fake_run(tmp_path / "b", overrides)
    resumed = fake_run(tmp_path / "b", overrides + ["resume=true"])
    a = runlog.read_rows(tmp_path / "a" / "metrics.jsonl")
    b = runlog.read_rows(tmp_path / "b" / "metrics.jsonl")
    assert runlog.strip_timing(a) == runlog.strip_timing(b)
    assert resumed == straight
    assert json.load(open(tmp_path / "a" / "results.json")) == json.load(open(tmp_path / "b" / "results.json"))
    # nothing written is lost: rows cut from metrics.jsonl were moved aside, and equal the new ones
    orphans = [f for f in os.listdir(tmp_path / "b") if f.startswith("metrics.orphaned-")]
    assert len(orphans) == 1  # every crash point here leaves rows after its last checkpoint
    cut = runlog.read_rows(tmp_path / "b" / orphans[0])
    assert cut and runlog.strip_timing(cut) == runlog.strip_timing(b[len(before) - len(cut) : len(before)])
    # a finished run resumes to nothing new
    again = fake_run(tmp_path / "b", overrides + ["resume=true"])
    assert again == straight and len(runlog.read_rows(tmp_path / "b" / "metrics.jsonl")) == len(b)


@pytest.mark.parametrize("signal_at", [3, 8, 9])  # mid stage 0, its last chunk, stage 1's first
def test_sigterm_stops_with_a_checkpoint_and_resumes(tmp_path, stub_env, signal_at):
    overrides = ["task=map1_to_map2", "agent=sf_rl_transfer", "seed=1"] + TINY
    straight = fake_run(tmp_path / "a", overrides)
    with pytest.raises(resume.Stopped) as stopped:
        fake_run(tmp_path / "b", overrides, signal_at=signal_at)
    assert stopped.value.code == resume.STOPPED_RC and "resume=true" in stopped.value.msg
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is gone with the run
    rows = runlog.read_rows(tmp_path / "b" / "metrics.jsonl")
    assert [r["chunk"] for r in rows if r["event"] == "train"][-1] == (signal_at - 1) % 8 + 1
    resumed = fake_run(tmp_path / "b", overrides + ["resume=true"])
    assert resumed == straight
    assert not [f for f in os.listdir(tmp_path / "b") if f.startswith("metrics.orphaned-")]  # nothing redone
    a, b = (runlog.read_rows(tmp_path / d / "metrics.jsonl") for d in "ab")
    assert runlog.strip_timing(a) == runlog.strip_timing(b)


def test_resume_refusals(tmp_path, stub_env):
    overrides = ["task=map1", "agent=sf_rl"] + TINY
    with pytest.raises(cli.ConfigError, match="holds no run to continue"):
        fake_run(tmp_path / "none", overrides + ["resume=true"])
    with pytest.raises(Crash):
        fake_run(tmp_path / "r", overrides, crash_after=3)
    with pytest.raises(cli.ConfigError, match=r"differs from the run's .*agent.lr \(run: 2.5e-05, now: 0.001\)"):
        fake_run(tmp_path / "r", overrides + ["resume=true", "agent.lr=1e-3"])
    # resume=<path> continues that run; log / checkpoint settings may change
    rows = fake_run(None, overrides + [f"resume={tmp_path / 'r'}", "log.plots=false"])
    assert rows == fake_run(tmp_path / "s", overrides)
    # resume=auto starts a run that is not there, and continues one that is
    assert fake_run(tmp_path / "t", overrides + ["resume=auto"]) == rows


def test_compile_cache_beside_the_run_dir_unless_one_is_named(tmp_path, stub_env):
    """run.compile_cache=auto (the default) opens JAX's persistent cache in .jaxcache beside the run
    directory, unless one is named already; off leaves it; a directory is used as given."""
    from sfjax.cli.compile_ahead import use_compile_cache

    named, enabled = jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache
    beside = str(tmp_path / "runs" / ".jaxcache")
    try:
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", None)
        fake_run(tmp_path / "runs" / "a", ["task=map1", "agent=dqn"] + TINY)
        assert jax.config.jax_compilation_cache_dir == beside
        assert use_compile_cache("auto", str(tmp_path / "elsewhere" / "b")) == beside  # a named one stays
        assert use_compile_cache("off", str(tmp_path / "b")) is None
        assert jax.config.jax_compilation_cache_dir == beside
        mine = str(tmp_path / "mine")
        assert use_compile_cache(mine, str(tmp_path / "b")) == mine == jax.config.jax_compilation_cache_dir
        jax.config.update("jax_enable_compilation_cache", False)  # JAX_ENABLE_COMPILATION_CACHE=false
        assert use_compile_cache("auto", str(tmp_path / "b")) is None
        # a run saved before the key existed (or run.final_test_eps), or resumed with another cache, continues
        cfg = tmp_path / "runs" / "a" / "config.yaml"
        saved = yaml.safe_load(cfg.read_text())
        del saved["run"]["compile_cache"], saved["run"]["final_test_eps"]
        cfg.write_text(yaml.safe_dump(saved))
        over = ["task=map1", "agent=dqn", "resume=true"] + TINY
        assert fake_run(tmp_path / "runs" / "a", over) == fake_run(
            tmp_path / "runs" / "a", over + ["run.compile_cache=off"]
        )
    finally:
        jax.config.update("jax_compilation_cache_dir", named)
        jax.config.update("jax_enable_compilation_cache", enabled)


# ---- Hydra app: runs and sweeps ---------------------------------------------------------------


def _cli(args, cwd, **env):
    e = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]),
        "SFJAX_TEST_STUB_ENV": "1",
        "JAX_PLATFORMS": "cpu",
        **env,
    }
    return subprocess.run(
        [sys.executable, "-m", "sfjax.train", *args, "trainer=test_cli:make_fake_stage"],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
        env=e,
    )


# ---- the real trainer ---------------------------------------------------------------------------


@pytest.mark.learning
@pytest.mark.skipif(
    bool(os.environ.get("SFJAX_SKIP_SLOW")), reason="SFJAX_SKIP_SLOW: compiles the real trainer (minutes)"
)
def test_real_trainer_end_to_end_and_resume(tmp_path):
    """A tiny real run, then the same run killed after 2 chunks and resumed: identical rows."""
    trainer = pytest.importorskip("sfjax.agent.trainer")
    stages = {}

    def cached_stage(agent, net, run, env, k, old_envs):  # one compile for the three runs
        if k not in stages:
            stages[k] = trainer.make_stage(agent, net, run, env, k, old_envs)
        st = stages[k]
        return types.SimpleNamespace(
            init=st.init,
            evaluate=st.evaluate,
            final_test=st.final_test,
            env_steps=st.env_steps,
            abstract_state=st.abstract_state,
            compile_jobs=st.compile_jobs,
            run_chunk=lambda ts: (crash_check(), st.run_chunk(ts))[1],
        )

    overrides = [
        "task=map1",
        "agent=sf_rl",
        "preset=cpu",
        "env.image_size=16",
        "env.step_limit=20",
        "run.num_envs=2",
        "run.chunk_steps=20",
        "run.steps_per_stage=60",
        "run.eval_every=60",
        "run.eval_steps=20",
        "run.eval_envs=2",
        "run.final_test_episodes=3",
        "agent.learning_starts=20",
        "agent.update_every=4",
        "agent.batch_size=8",
        "agent.replay_capacity=64",
        "checkpoint.every_chunks=2",
        "log.progress=false",
        "log.media=off",  # the stage-end media's own test: tests/test_eval.py
    ]
    straight = fake_run(tmp_path / "a", overrides, make_stage=cached_stage)
    assert [r["method"] for r in straight] == ["astar", "sf_rl"]
    with pytest.raises(Crash):
        fake_run(tmp_path / "b", overrides, crash_after=2, make_stage=cached_stage)
    assert fake_run(tmp_path / "b", overrides + ["resume=true"], make_stage=cached_stage) == straight
    a = runlog.read_rows(tmp_path / "a" / "metrics.jsonl")
    b = runlog.read_rows(tmp_path / "b" / "metrics.jsonl")
    assert runlog.strip_timing(a) == runlog.strip_timing(b)
    assert [r["updates"] for r in a if r["event"] == "train"] == [0, 5, 10]
    # the A* row is the planner over the final test's starts
    from sfjax.mazes import rollout

    env = cli_loop.make_env("map1", {"image_size": 16, "step_limit": 20})
    policy = rollout.astar_policy(env)
    want = jax.jit(lambda r: rollout.evaluate(env, policy, r, 3))(jax.random.PRNGKey(12345)).summary()
    assert {k: straight[0][k] for k in want if k in straight[0]} == pytest.approx(
        {k: v for k, v in want.items() if k in straight[0]}
    )
    assert straight[0]["successes"] == 3
    # the stage's policy export: far smaller than a checkpoint, the same greedy actions as the
    # restored TrainState's test values, and the same bytes from the resumed run
    import sfjax
    from sfjax.checkpoints import Checkpoints

    def size(path):
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())

    ckpts = Checkpoints(tmp_path / "a" / "checkpoints")
    pos = ckpts.latest()
    ts = ckpts.restore(pos, stages[0].abstract_state())
    ckpts.close()
    export = tmp_path / "a" / "policy" / "stage0"
    assert size(export) * 4 < size(tmp_path / "a" / "checkpoints" / str(pos))
    pol = sfjax.load_policy(tmp_path / "a")
    assert (pol.task, pol.task_map, pol.stage, pol.env_config["source"]) == (0, "map1", 0, "map1")
    top = 255 if pol.obs_dtype == "uint8" else 5.0
    obs = jax.random.uniform(jax.random.PRNGKey(3), (8,) + pol.observation_shape, maxval=top).astype(pol.obs_dtype)
    q = jax.jit(lambda o: stages[0].learner.q_task(ts.params, ts.memory, o, 0, 0))(obs)
    np.testing.assert_array_equal(jax.jit(pol.policy)(obs, jax.random.PRNGKey(0)), np.argmax(q, -1))
    arrays = [
        json.loads((d / "policy" / "stage0" / "policy.json").read_text())["arrays"]
        for d in (tmp_path / "a", tmp_path / "b")
    ]
    assert arrays[0] == arrays[1]


def test_steps_to_astar_reads_the_first_crossing_of_90_percent():
    cfg = {"task": {"name": "map1", "stages": ["map1"]}, "method": "dqn", "seed": 4}
    rows = [dict(event="astar", stage=0, test_map="map1", reward_mean=0.8)]
    for step, rm in ((0, [-1.0, -1.0]), (10, [0.75, 0.5]), (20, [0.9, 0.8]), (30, [0.1, 0.9])):
        rows.append(
            dict(
                event="eval", stage=0, task=0, task_map="map1", env_steps=step, reward_mean=rm, success_rate=[0.5, 0.5]
            )
        )
    late = {**cfg, "seed": 6}
    late_rows = rows[:1] + [dict(r, reward_mean=[-2.0]) for r in rows[1:]]
    (out,) = report.steps_to_astar([(cfg, rows), (late, late_rows)])
    assert out["threshold"] == pytest.approx(0.72)
    assert out["per_seed"] == {"map1/4": 10, "map1/5": 20, "map1/6": None}  # seed 6 never gets there
    # mean of the three seeds: 0.75+0.5-2 < 0, (0.9+0.8-2)/3 < 0.72 ... never
    assert out["steps_mean_curve"] is None and out["last_test_step"] == 30
    (same,) = report.steps_to_astar([(cfg, rows), (cfg, rows)])  # one label twice: both kept
    assert same["per_seed"] == {"map1/4": 10, "map1/5": 20, "map1/4#2": 10, "map1/5#2": 20}
    (two,) = report.steps_to_astar([(cfg, rows)])
    assert two["steps_mean_curve"] == 20  # (0.75+0.5)/2 = 0.625 < 0.72 <= (0.9+0.8)/2
    assert "| map1 | dqn | 0.720 | 20 | map1/4: 10, map1/5: 20 | not by 30 |" in report.steps_to_astar_markdown([two])
    # a transfer agent's stage 0 is the from-scratch method; its stage 1 meets runs of task=map2
    ft = {
        "task": {"name": "map1_to_map2", "stages": ["map1", "map2"]},
        "method": "dqn_finetune",
        "seed": 0,
        "agent": {"kind": "dqn", "transfer": "finetune"},
    }
    ft_rows = [
        dict(event="astar", stage=0, test_map="map1", reward_mean=0.8),
        dict(event="astar", stage=1, test_map="map2", reward_mean=0.6),
        dict(event="eval", stage=0, task=0, task_map="map1", env_steps=10, reward_mean=0.9),
        dict(event="eval", stage=1, task=0, task_map="map1", env_steps=10, reward_mean=0.1),
        dict(event="eval", stage=1, task=1, task_map="map2", env_steps=10, reward_mean=0.7),
    ]
    got = {(r["map"], r["method"]): r for r in report.steps_to_astar([(cfg, rows), (ft, ft_rows)])}
    assert set(got) == {("map1", "dqn"), ("map2", "dqn_finetune")}
    assert got[("map1", "dqn")]["per_seed"] == {"map1/4": 10, "map1/5": 20, "map1_to_map2/0": 10}
    assert got[("map2", "dqn_finetune")]["steps_mean_curve"] == 10
    ft_rows[-1]["success_rate"] = 0.95
    got = {(r["map"], r["method"]): r for r in report.steps_to_astar([(ft, ft_rows)])}
    assert got[("map2", "dqn_finetune")]["steps_success_mean_curve"] == 10
    # DQN-FixFeature runs the same stage 0 as DQN-Finetune: drawn once; one with another lr is not
    fix = {**ft, "method": "dqn_fixfeature", "agent": {**ft["agent"], "transfer": "fix_features"}}
    other_lr = {**ft, "agent": {**ft["agent"], "lr": 1e-4}}
    curves = report.curves_by_map([(ft, ft_rows), (fix, ft_rows), (other_lr, ft_rows)])
    assert [(t, s) for t, s, _ in curves[("map1", "dqn")]] == [("map1_to_map2", 0)] * 2
    assert set(curves) == {("map1", "dqn"), ("map2", "dqn_finetune"), ("map2", "dqn_fixfeature")}


def test_a_state_too_big_for_the_device_is_refused_before_training(tmp_path, stub_env, monkeypatch):
    """The TrainState's size is checked against the device's allocator limit when a stage is built
    (the check reads abstract_state(): no compile, no step), and the error names what to lower."""
    import flax
    import jax
    import jax.numpy as jnp

    @flax.struct.dataclass
    class State:
        replay: object
        next_frames: object

    def big_stage(agent, net, run, env, k, old_envs):
        st = FakeStage(agent, net, run, env, k, old_envs)
        frames = jax.ShapeDtypeStruct((run.num_seeds, 1000, 1000), jnp.float32)  # 4 MB per seed
        st.abstract_state = lambda: State(replay=frames, next_frames=None)
        return st

    monkeypatch.setattr(memory, "device_memory_limit", lambda: 10_000_000)  # 10 MB
    overrides = ["task=map1", "agent=sf_rl", "run.num_seeds=3", "log.progress=false", "log.tensorboard=false"]
    with pytest.raises(
        cli.ConfigError, match=r"needs 0\.012 GB \(0\.012 GB of replay.* allows 0\.01 GB; lower run\.num_seeds=3"
    ):
        fake_run(tmp_path / "big", overrides, make_stage=big_stage)
    # two seeds fit: the run goes on (and trains)
    rows = fake_run(tmp_path / "fits", overrides[:2] + ["run.num_seeds=2"] + overrides[3:], make_stage=big_stage)
    assert any(r["method"] == "sf_rl" for r in rows)


def _gpu_script_env(out):
    """The environment scripts/gpu_*.sh run under in the tests: the stub env, the CPU."""
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]),
        "SFJAX_TEST_STUB_ENV": "1",
        "JAX_PLATFORMS": "cpu",
        "PYTHON": sys.executable,
    }


@pytest.mark.slow  # the GPU launcher's training subprocesses, here on the CPU
def test_gpu_runs_script_runs_entries_of_several_tasks_and_packs_each(tmp_path):
    """scripts/gpu_runs.sh TASK BUDGET AGENT,TASK2:AGENT@F: one process per entry, run dirs
    multirun/gpu/<task>/<agent>, a status line each, and one tgz per task without checkpoints;
    @F sets that process's share of the GPU memory, the others get 0.9 / entries."""
    import tarfile

    out = tmp_path / "out"
    out.mkdir()
    e = _gpu_script_env(out)
    p = subprocess.run(
        [
            "bash",
            os.path.join(ROOT, "scripts", "gpu_runs.sh"),
            "--out",
            str(out),
            "map1",
            "300",
            "sf_rl,map2:dqn@0.3",
            *TINY,
            "log.tensorboard=false",
            "trainer=test_cli:make_fake_stage",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=e,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    assert "map1/sf_rl: exit status 0" in p.stdout and "map2/dqn: exit status 0" in p.stdout, p.stdout
    for task, agent in (("map1", "sf_rl"), ("map2", "dqn")):
        run = tmp_path / "multirun" / "gpu" / task / agent
        assert json.load(open(run / "results.json"))[-1]["method"] == agent
        with tarfile.open(out / f"{task}.tgz") as tar:
            names = tar.getnames()
        assert f"{task}/{agent}/metrics.jsonl" in names and not any("checkpoints" in n for n in names)
    assert "mem_fraction=0.45 " in open(tmp_path / "multirun" / "gpu" / "map1" / "sf_rl.log").read()
    assert "mem_fraction=0.3 " in open(tmp_path / "multirun" / "gpu" / "map2" / "dqn.log").read()
    # GPU_RUNS_TAG: the same task and agent again, with other overrides, in a directory of its own
    p = subprocess.run(
        [
            "bash",
            os.path.join(ROOT, "scripts", "gpu_runs.sh"),
            "--out",
            str(out),
            "map2",
            "300",
            "dqn@0.3",
            *TINY,
            "log.tensorboard=false",
            "trainer=test_cli:make_fake_stage",
            "agent.gamma=0.9",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env={**e, "GPU_RUNS_TAG": "g09"},
    )
    assert p.returncode == 0 and "map2_g09/dqn: exit status 0" in p.stdout, p.stdout + p.stderr
    tagged = tmp_path / "multirun" / "gpu" / "map2_g09" / "dqn"
    assert json.load(open(tagged / "results.json"))[-1]["test_map"] == "map2"
    assert "agent.gamma=0.9" in open(tagged.parent / "dqn.log").read()
    with tarfile.open(out / "map2_g09.tgz") as tar:
        assert "map2_g09/dqn/metrics.jsonl" in tar.getnames()
    assert "agent.gamma=0.9" not in open(tmp_path / "multirun" / "gpu" / "map2" / "dqn.log").read()


@pytest.mark.slow  # the GPU launcher's training subprocesses, here on the CPU
def test_gpu_runs_detached_and_gpu_wait_pack_what_finished(tmp_path):
    """gpu_runs.sh --detach returns at once with its runs going in a process group of their own; gpu_wait.sh
    reports them running (exit 1) until they end, then exits 0 and packs --out DIR/NAME.tgz."""
    import tarfile

    out = tmp_path / "out"
    out.mkdir()
    e = _gpu_script_env(out)
    script = lambda name: os.path.join(ROOT, "scripts", name)
    p = subprocess.run(
        [
            "bash",
            script("gpu_runs.sh"),
            "--detach",
            "map1",
            "300",
            "sf_rl",
            *TINY,
            "log.tensorboard=false",
            "trainer=test_cli:make_fake_stage",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        env=e,
    )
    assert p.returncode == 0 and "detached" in p.stdout, p.stdout + p.stderr
    now = subprocess.run(
        ["bash", script("gpu_wait.sh"), "--out", str(out), "0", "early"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        env=e,
    )
    assert now.returncode == 1 and "1 runner(s) still going" in now.stdout, now.stdout + now.stderr
    done = subprocess.run(
        ["bash", script("gpu_wait.sh"), "--out", str(out), "500", "late"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=e,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 runner(s) still going" in done.stdout and "map1/sf_rl: exit status 0" in done.stdout, done.stdout
    with tarfile.open(out / "late.tgz") as tar:
        names = tar.getnames()
    assert "./map1/sf_rl/metrics.jsonl" in names and not any("checkpoints" in n for n in names), names
    assert not list((tmp_path / "multirun" / "gpu").glob("running.*"))  # the runner removed its marker
    assert not (out / "map1.tgz").exists()  # the detached runner packs nothing itself
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    lost = subprocess.run(
        ["bash", script("gpu_wait.sh"), "--out", str(out), "5"],
        cwd=fresh,
        capture_output=True,
        text=True,
        timeout=60,
        env=e,
    )
    assert lost.returncode == 2 and "no multirun/gpu" in lost.stderr, lost.stdout + lost.stderr
