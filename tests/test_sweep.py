"""Sweeps: the members of one program (sweep.agent lists x run.num_seeds, sfjax.members), their
sharding over local devices (sweep.devices), the Hydra launchers that replace ``shard=i/n``, and
what is refused before any compile.

The default run holds only the refusals and the bookkeeping (milliseconds). The training runs are
``slow`` (``python -m pytest -m slow tests/test_sweep.py``): a sweep against its members run one at a
time, the same sweep sharded over 1, 2 and 4 (host) devices in a subprocess, two jobs under
submitit's local launcher (with a SIGTERM and resume=auto) and under joblib.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import types

import pytest
from omegaconf import OmegaConf

import test_cli  # its fake trainer (and, in a job with SFJAX_TEST_STUB_ENV, its stub env)
from test_pose import TINY as TINY_REAL
from sfjax import members, report, runlog, train
from sfjax.cli import compose as cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# tests/test_trainer.py's 4 x 5 maze (a 2 x 3 room): its env step compiles in a fraction of map1's
TINY = """#####
#...#
#..G#
#####"""
# The tiny real run of the other CLI tests (test_pose.TINY: 3 chunks of 20 env steps), updating every
# 4 env steps, with no outputs beyond the rows and the compiles in line.
REAL = TINY_REAL + [
    "task.name=tiny4x5",
    "agent.update_every=4",
    "log.tensorboard=false",
    "log.plots=false",
    "run.background_compile=false",
]


def _refused(overrides) -> str:
    with pytest.raises(cli.ConfigError) as e:
        cli.check_overrides(overrides)
    return str(e.value)


# ---- refused before any compile ------------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides, says",
    [
        (["sweep.agent.batch_size=[32,64]"], "sweep.agent.batch_size: agent.batch_size cannot differ"),
        (["sweep.agent.learning_starts=[0,10]"], "sweep.agent.learning_starts: agent.learning_starts cannot differ"),
        (["sweep.network.feature_dim=[8,16]"], "sweep.network.*: network.* cannot differ"),
        (["sweep.run.num_envs=[2,4]"], "sweep.run.*: run.* cannot differ"),
        (["sweep.agent.huber_delta=[1,2]"], "agent 'sf_rl' does not read agent.huber_delta per member"),
        (["agent=dqn", "sweep.agent.recon_weight=[0.1,1]"], "agent 'dqn' does not read agent.recon_weight"),
        (["sweep.agent.lr=[1e-4,-1]"], "sweep.agent.lr: -1.0 is out of range (valid: a finite number > 0)"),
        (["sweep.agent.gamma=[0.9,1.5]"], "sweep.agent.gamma: 1.5 is out of range"),
        (["sweep.agent.lr=[]"], "sweep.agent.lr=[]: give at least one value"),
        (["sweep.agent.lr=1e-4,2e-4"], "is a sweep: add -m (multirun) to run one job per value (the members of one"),
        (["sweep.agent.lr=[1e-4,2e-4]", "run.num_seeds=3", "sweep.devices=4"], "6 member(s)"),
        (["sweep.devices=0"], "sweep.devices=0: expected a positive integer or all"),
        (["shard=1/2"], "shard= was removed: run a -m sweep's jobs on several machines with a Hydra launcher"),
    ],
)
def test_what_cannot_be_member_wise_is_refused_with_the_valid_keys(overrides, says):
    msg = _refused(overrides)
    assert says in msg and "\n" not in msg
    if "cannot differ" in msg:  # the valid keys named
        assert msg.endswith(", ".join("sweep.agent." + k for k in members.MEMBER_KEYS))
    if "does not read" in msg:
        kind = "dqn" if "agent=dqn" in overrides else "sf_rl"
        assert msg.endswith(", ".join("sweep.agent." + k for k in members.member_keys(kind)))


def test_shard_on_the_command_line_exits_with_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["-m", "seed=0,1", "shard=0/2"])  # refused before Hydra's app starts
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith("sfjax.train: error: shard= was removed") and "hydra/launcher=" in err


def test_a_saved_config_with_shard_reads_only_with_the_kept_value():
    cfg = cli.train_config(cli.compose(["task=map1"]))
    assert cli.drop_retired({**cfg, "shard": None}) == cli.drop_retired(cfg)
    assert cli.build({**cfg, "shard": None}).members == cli.build(cfg).members
    with pytest.raises(cli.ConfigError, match=r"shard='0/2': this option was removed; .* only with None"):
        cli.drop_retired({**cfg, "shard": "0/2"})
    # a run saved before sweep existed (no sweep key): one point, its seeds
    old = {k: v for k, v in cfg.items() if k != "sweep"}
    assert report.config_diff({**old, "shard": None}, cfg) == {} == report.config_diff(cfg, old)  # --compare
    old = cli.drop_retired({**old, "sweep": None})
    assert old["sweep"] == cfg["sweep"] and len(cli.build(old).members) == 1


def test_members_are_points_times_seeds_each_labelled():
    s = cli.build(
        cli.compose(
            ["task=map3", "sweep.agent.lr=[1e-5,2.5e-5,5e-5]", "sweep.agent.gamma=[0.9,0.99]", "run.num_seeds=2"]
        )
    )
    assert len(s.members) == 12 and s.stage_run().num_seeds == 12 and s.run.num_seeds == 2
    m = s.members[7]  # point 3 (lr 2.5e-5, gamma 0.99: lr is the slower key), seed 1
    assert (m.index, m.seed, m.hparams) == (7, 1, {"agent.lr": 2.5e-5, "agent.gamma": 0.99})
    assert [x.seed for x in s.members] == [0, 1] * 6
    assert members.label(m.hparams) == "agent.lr=2.5e-05,agent.gamma=0.99"
    plain = cli.build(cli.compose(["task=map3", "run.num_seeds=3", "seed=4"]))
    assert [(x.seed, dict(x.hparams)) for x in plain.members] == [(4, {}), (5, {}), (6, {})]
    assert cli.build(cli.compose(["sweep.agent.eps_decay_steps=[100,1000]"])).members[1].hparams == {
        "agent.eps_decay_steps": 1000.0
    }


def test_report_groups_a_sweeps_members_by_their_point():
    row = dict(test_map="map1", pretrain_map="map1", transfer_map=None, method="sf_rl", episodes=4)
    row.update(reward_mean=0.5, reward_std=0.1, steps_mean=5.0, steps_std=1.0)
    rows = [
        {**row, "seed": s, "successes": n, "member": i, "hparams": {"agent.lr": lr}}
        for i, (s, n, lr) in enumerate([(0, 1, 1e-4), (1, 2, 1e-4), (0, 3, 2e-4), (1, 4, 2e-4)])
    ]
    assert [report.table1(r)["hparams"] for r in rows] == [{"agent.lr": 1e-4}] * 2 + [{"agent.lr": 2e-4}] * 2
    md = report.table1_markdown(rows)
    assert "| map1 | sf_rl [agent.lr=0.0001] | map1 / - | 3/8 | 1, 2 |" in md
    assert "| map1 | sf_rl [agent.lr=0.0002] | map1 / - | 7/8 | 3, 4 |" in md
    cfg = {"task": {"name": "map1"}, "method": "sf_rl", "seed": 0, "run": {"seed": 0, "num_seeds": 2}}
    cfg["sweep"] = {"agent": {"lr": [1e-4, 2e-4]}}
    evals = [dict(event="eval", stage=0, task=0, task_map="map1", env_steps=10, reward_mean=[0.1, 0.2, 0.3, 0.4])]
    curves = report.curves_by_map([(cfg, evals)])
    assert sorted(curves) == [("map1", "sf_rl [agent.lr=0.0001]"), ("map1", "sf_rl [agent.lr=0.0002]")]
    assert [(seed, c[10][0]) for _, seed, c in curves[("map1", "sf_rl [agent.lr=0.0002]")]] == [(0, 0.3), (1, 0.4)]
    assert "member" not in report.table1(dict(row, seed=0, successes=1))  # a run without a sweep: as before


def test_requeue_only_under_the_slurm_launcher_with_resume_auto(tmp_path, monkeypatch):
    calls = tmp_path / "calls"
    fake = tmp_path / "bin" / "scontrol"
    fake.parent.mkdir()
    fake.write_text(f'#!/bin/sh\necho "$@" >> {calls}\n')
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}{os.pathsep}{os.environ['PATH']}")
    slurm = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    hc = lambda target, n=3: OmegaConf.create({"launcher": {"_target_": target, "max_num_timeout": n}})
    auto = types.SimpleNamespace(resume="auto")
    monkeypatch.delenv("SLURM_JOB_ID", raising=False)
    assert not train._requeue(hc(slurm), auto)  # not in a Slurm job
    monkeypatch.setenv("SLURM_JOB_ID", "77")
    monkeypatch.setenv("SLURM_ARRAY_JOB_ID", "70")
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "3")
    assert not train._requeue(hc("hydra._internal.core_plugins.basic_launcher.BasicLauncher"), auto)
    assert not train._requeue(hc(slurm), types.SimpleNamespace(resume=False))  # would not continue its run
    monkeypatch.setenv("SLURM_RESTART_COUNT", "3")
    assert not train._requeue(hc(slurm), auto)  # max_num_timeout requeues done
    assert not calls.exists()
    monkeypatch.setenv("SLURM_RESTART_COUNT", "2")
    assert train._requeue(hc(slurm), auto)
    assert calls.read_text() == "requeue 70_3\n"


def test_the_launcher_and_sweeper_configs_compose_on_their_plugins():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=cli.CONFIG_DIR, version_base=None, job_name="train"):
        hc = lambda o: compose(config_name="config", overrides=[o], return_hydra_config=True).hydra
        slurm, procs, search = hc("hydra/launcher=slurm"), hc("hydra/launcher=processes"), hc("hydra/sweeper=lr_search")
    assert slurm.launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert OmegaConf.to_container(slurm.launcher.additional_parameters) == {"requeue": True, "signal": "TERM@120"}
    assert slurm.launcher.max_num_timeout > 0 and slurm.launcher.gpus_per_node == 1
    assert procs.launcher._target_.endswith("JoblibLauncher") and procs.launcher.n_jobs == 2
    assert search.sweeper._target_.endswith("OptunaSweeper") and search.sweeper.direction == "maximize"
    assert dict(search.sweeper.params) == {"agent.lr": "tag(log, interval(1e-5, 1e-3))"}


# ---- training runs (slow) -------------------------------------------------------------------------


def _cached_stages():
    """make_stage that builds one Stage per stage index and reuses it, each run's own numbers in its
    hp (the per-member values live in TrainState.hp, so one compiled program serves every lr)."""
    from sfjax.agent import trainer

    stages = {}

    def make(agent, net, run, env, k, old_envs, **kw):
        if k not in stages:
            stages[k] = trainer.make_stage(agent, net, run, env, k, old_envs, **kw)
        st, hp = stages[k], trainer.default_hparams(agent)
        return types.SimpleNamespace(
            init=lambda rng, prev=None, hparams=None: st.init(rng, prev, hparams=hparams or hp),
            **{n: getattr(st, n) for n in ("evaluate", "final_test", "env_steps", "run_chunk", "old_task_eqs")},
        )

    return make


def _per_member(rows, n: int) -> list[list[dict]]:
    """The train / eval rows of a run as each member's own: lists [n] indexed by member."""
    out = [[] for _ in range(n)]
    for r in rows:
        if r["event"] not in ("train", "eval"):
            continue
        for i in range(n):
            pick = lambda v: v[i] if isinstance(v, list) and len(v) == n else v
            out[i].append({k: pick(v) for k, v in runlog.strip_timing([r])[0].items() if k != "steps_per_sec"})
    return out


def _assert_close_rows(a: list[dict], b: list[dict], rtol: float):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], float) and isinstance(y[k], float):
                assert x[k] == pytest.approx(y[k], rel=rtol, abs=1e-6), (k, x, y)
            else:
                assert x[k] == y[k], (k, x, y)


@pytest.mark.slow  # two compiled real stages (the 4-member sweep, the one-member run): ~4 minutes
def test_a_sweeps_members_are_its_configs_run_one_at_a_time(tmp_path):
    """2 learning rates x 2 seeds in one program: each member's rows, final tests and labels are
    those of ``agent.lr=<its lr> seed=<its seed>`` run alone. Not bit for bit: a vmapped update's
    batched convolutions and reductions round differently from the one-member program's (XLA picks
    other kernels for a batch axis), about 1e-7 relative per update (tests/test_trainer.py's per-seed
    check measures the same), so the rows agree to rtol 1e-4 after the run's 10 updates."""
    maze = tmp_path / "tiny4x5.txt"
    maze.write_text(TINY + "\n")
    real = REAL + [f"task.stages=[{maze}]"]
    sweep = train.run(cli.compose(real + ["sweep.agent.lr=[1e-3,3e-3]", "run.num_seeds=2"]), run_dir=tmp_path / "sweep")
    fin = [r for r in sweep if r["method"] != "astar"]
    assert [(r["member"], r["seed"], r["hparams"]) for r in fin] == [
        (0, 0, {"agent.lr": 1e-3}),
        (1, 1, {"agent.lr": 1e-3}),
        (2, 0, {"agent.lr": 3e-3}),
        (3, 1, {"agent.lr": 3e-3}),
    ]
    assert json.load(open(tmp_path / "sweep" / "results.json")) == sweep
    rows = _per_member(runlog.read_rows(tmp_path / "sweep" / "metrics.jsonl"), 4)
    make = _cached_stages()
    for m, (lr, seed) in enumerate([("1e-3", 0), ("1e-3", 1), ("3e-3", 0), ("3e-3", 1)]):
        d = tmp_path / f"lr{lr}_seed{seed}"
        alone = train.run(cli.compose(real + [f"agent.lr={lr}", f"seed={seed}"]), make_stage=make, run_dir=d)
        want = {k: v for k, v in fin[m].items() if k not in ("member", "hparams")}
        _assert_close_rows([want], [alone[-1]], rtol=1e-4)
        _assert_close_rows(rows[m], _per_member(runlog.read_rows(d / "metrics.jsonl"), 1)[0], rtol=1e-4)
    losses = [[r["sf_td"] for r in rows[m] if r["event"] == "train" and r["sf_td"] is not None] for m in (0, 2)]
    assert len(losses[0]) == 2 and losses[0][-1] != losses[1][-1]  # the lr reaches the update
    assert report.main([str(tmp_path)]) == 0  # the report reads the sweep beside the runs
    table = open(tmp_path / "table1.md").read()
    assert (
        "| tiny4x5 | sf_rl [agent.lr=0.001] | tiny4x5 / - |" in table
        and "| tiny4x5 | sf_rl [agent.lr=0.003] |" in table
    )


SHARDED = r"""
import json, os, sys
import jax, numpy as np
from sfjax import make_env
from sfjax.agent import trainer
from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig
from sfjax.mazes import parse

env = make_env(parse(os.environ["TINY"], name="tiny4x5"), image_size=16, step_limit=20)
agent = AgentConfig(kind="dqn", batch_size=8, learning_starts=8, update_every=2, replay_capacity=64,
                    target_update_every=3, eps_decay_steps=100)
net = NetworkConfig(conv_features=(8, 8), conv_kernels=(4, 3), conv_strides=(2, 1), feature_dim=16, dtype="float32")
run = RunConfig(num_envs=2, chunk_steps=8, num_seeds=4, eval_envs=2, eval_steps=8, final_test_episodes=2)
keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in (0, 1, 0, 1)])
out = {}
for d in map(int, sys.argv[1:]):
    st = trainer.make_stage(agent, net, run, env, 0, devices=d)
    ts = st.init(keys, hparams={"lr": [1e-3, 1e-3, 3e-3, 3e-3]})
    for _ in range(3):
        ts, m = st.run_chunk(ts)
    shards = {len(x.sharding.device_set) for x in jax.tree_util.tree_leaves(ts)}
    ev = st.evaluate(ts, keys, 0)
    fin = st.final_test(ts, 0)
    out[d] = dict(shards=sorted(shards), loss=np.asarray(m["dqn"]).tolist(), updates=np.asarray(m["updates"]).tolist(),
                  q=np.asarray(jax.tree_util.tree_leaves(ts.params)[0]).ravel()[:64].tolist(),
                  eval=np.asarray(ev["reward_mean"]).tolist(), final=[f["reward_mean"] for f in fin])
json.dump(out, open(os.environ["OUT_JSON"], "w"))
try:
    trainer.make_stage(agent, net, RunConfig(num_envs=2, chunk_steps=8, num_seeds=3), env, 0, devices=2)
except ValueError as e:
    print("REFUSED", e)
"""


@pytest.mark.slow  # a subprocess with 4 host devices compiling one DQN stage three times: ~3 minutes
def test_members_sharded_over_1_2_4_devices_give_the_same_members(tmp_path):
    """sweep.devices: the members axis split over a Mesh of host devices (shard_map, no collective);
    each device runs the vmapped program of its members / devices members, so a member's numbers
    are the one-device run's up to the rounding of a smaller batch (rtol 1e-5 here)."""
    out = tmp_path / "out.json"
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu", "OUT_JSON": str(out), "TINY": TINY}
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    p = subprocess.run(
        [sys.executable, "-c", SHARDED, "1", "2", "4"], capture_output=True, text=True, timeout=900, env=env
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert "REFUSED 3 member(s) do not split over 2 devices" in p.stdout, p.stdout
    res = json.loads(out.read_text())
    assert [res[d]["shards"] for d in ("1", "2", "4")] == [[1], [2], [4]]
    assert res["1"]["updates"] == [8, 8, 8, 8] and res["1"]["loss"][0] != res["1"]["loss"][2]  # lr per member
    for d in ("2", "4"):
        for key in ("loss", "q", "eval", "final"):
            assert res[d][key] == pytest.approx(res["1"][key], rel=1e-5, abs=1e-7), (d, key)


def _launch(args, cwd, **env):
    e = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]),
        "SFJAX_TEST_STUB_ENV": "1",
        "JAX_PLATFORMS": "cpu",
        **env,
    }
    return subprocess.run(
        [sys.executable, "-m", "sfjax.train", *args], cwd=cwd, capture_output=True, text=True, timeout=600, env=e
    )


FAKE = [
    "task=map1",
    "agent=sf_rl",
    "preset=cpu",
    "run.steps_per_stage=2000",
    "run.chunk_steps=250",
    "run.eval_every=500",
    "checkpoint.every_chunks=2",
    "log.progress=false",
    "log.tensorboard=false",
]


def make_preempted_stage(agent, net, run, env, k, old_envs):
    """test_cli's fake stage that sends its process SIGTERM once, at env step 1000 of seed 1 (as
    Slurm does to a preempted job) when PREEMPT_DIR is set."""
    st = test_cli.FakeStage(agent, net, run, env, k, old_envs)
    chunk = st.run_chunk

    def run_chunk(ts):
        mark = os.path.join(os.environ.get("PREEMPT_DIR", ""), f"seed{run.seed}")
        if os.environ.get("PREEMPT_DIR") and run.seed == 1 and int(ts["steps"]) >= 1000 and not os.path.exists(mark):
            open(mark, "w").close()
            os.kill(os.getpid(), signal.SIGTERM)
        return chunk(ts)

    st.run_chunk = run_chunk
    return st


@pytest.mark.slow  # Hydra multiruns of subprocess jobs (the fake trainer): about a minute each
@pytest.mark.parametrize("launcher", ["submitit_local", "joblib"])
def test_launchers_run_two_jobs_and_resume_auto_continues_them(tmp_path, launcher):
    """Two jobs of a -m sweep under a launcher, then the sweep again with resume=auto. Under
    submitit the seed-1 job gets SIGTERM halfway (a preemption): it stops at its checkpoint, and the
    second launch continues it to the rows of a run never stopped. (joblib's pool ends its other
    workers when one fails, so there both jobs just run, and resume=auto finds them finished.)"""
    sweep = tmp_path / "multirun"
    args = ["-m", f"hydra/launcher={launcher}", "seed=0,1", *FAKE, f"hydra.sweep.dir={sweep}", "resume=auto"]
    args += ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else ["hydra.launcher.timeout_min=10"]
    args += ["trainer=test_sweep:make_preempted_stage"]
    preempt = tmp_path / "preempt"
    preempt.mkdir()
    p = _launch(args, tmp_path, **({"PREEMPT_DIR": str(preempt)} if launcher == "submitit_local" else {}))
    runs = {os.path.basename(r).split(",")[0]: r for r in report.find_runs(sweep)}
    assert sorted(runs) == ["seed0", "seed1"], (p.stdout[-2000:], p.stderr[-3000:])
    assert os.path.exists(os.path.join(runs["seed0"], "results.json"))
    if launcher == "submitit_local":
        assert (preempt / "seed1").exists() and p.returncode != 0
        assert not os.path.exists(os.path.join(runs["seed1"], "results.json"))  # stopped at its checkpoint
    else:
        assert p.returncode == 0, p.stderr[-3000:]
    q = _launch(args, tmp_path)  # resume=auto: each job continues its own run (or finds it finished)
    assert q.returncode == 0, q.stderr[-3000:]
    r = _launch(
        [*FAKE, "seed=1", f"hydra.run.dir={tmp_path / 'straight'}", "trainer=test_cli:make_fake_stage"], tmp_path
    )
    assert r.returncode == 0, r.stderr[-3000:]
    a = runlog.strip_timing(runlog.read_rows(tmp_path / "straight" / "metrics.jsonl"))
    b = runlog.strip_timing(runlog.read_rows(os.path.join(runs["seed1"], "metrics.jsonl")))
    assert a == b
    assert json.load(open(os.path.join(runs["seed1"], "results.json")))[1]["seed"] == 1
    assert report.main([str(sweep)]) == 0 and "| map1 | astar |" in open(sweep / "table1.md").read()


@pytest.mark.slow  # an Optuna search of two trials (the fake trainer, one process): ~30 s
def test_lr_search_trains_each_trial_and_maximises_its_objective(tmp_path):
    sweep = tmp_path / "search"
    args = ["-m", "hydra/sweeper=lr_search", "hydra.sweeper.n_trials=2", *FAKE, f"hydra.sweep.dir={sweep}"]
    p = _launch(args + ["trainer=test_cli:make_fake_stage"], tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    runs = report.find_runs(sweep)
    assert len(runs) == 2
    lrs = [OmegaConf.load(os.path.join(r, "config.yaml")).agent.lr for r in runs]
    assert len(set(lrs)) == 2 and all(1e-5 <= lr <= 1e-3 for lr in lrs)
    got = OmegaConf.load(sweep / "optimization_results.yaml")
    best = max(train.objective(json.load(open(os.path.join(r, "results.json")))) for r in runs)
    assert got.best_value == pytest.approx(best)
