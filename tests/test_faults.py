"""What a run survives and what it refuses (docs/TRAINING.md, "What sfjax promises").

The default run keeps the millisecond checks; the rest is marked ``faults``
(``python -m pytest -m faults``): kill -9 at several points of a run and its resume, damaged
checkpoints of each kind, a full disk, signals during a compile, a member of the vmapped seeds
going non-finite, a failing job of a sweep, fuzzed layout files, bad viewer input. They run the
fake trainer of test_cli (``FakeStage``, stub env and A*), in this process or as
``python -m sfjax.train ... trainer=test_faults:make_stage`` subprocesses; this module's hooks
(environment variables ``SFJAX_TEST_*``, read in such a subprocess) kill it, fill its disk or slow
its compile at the chosen point.
"""

from __future__ import annotations

import errno
import glob
import json
import os
import signal
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfjax import checkpoints, runlog
from sfjax.cli import loop as cli_loop
from sfjax.cli import stop as cli_stop
from sfjax.mazes import layout as layout_lib
import test_cli
from test_cli import CRASH, ROOT, TINY, Crash, FakeStage, fake_run

stub_env = test_cli.stub_env  # the fixture, here too

# ---- hooks for the subprocesses ---------------------------------------------------------------

_CALLS: dict = {}


def _nth(what: str, spec: str | None) -> bool:
    """Whether this is call N of ``what``, for a spec ``what:N``."""
    _CALLS[what] = _CALLS.get(what, 0) + 1
    return spec is not None and spec.split(":")[0] == what and _CALLS[what] == int(spec.split(":")[1])


def _kill(what: str) -> None:
    if _nth(what, os.environ.get("SFJAX_TEST_KILL")):
        os.kill(os.getpid(), signal.SIGKILL)


class HookedStage(FakeStage):
    """FakeStage with the subprocess hooks: kill -9 in chunk N or final test N, a long real XLA
    compile in the first chunk (SFJAX_TEST_SLOW_COMPILE), a failure for one seed's job."""

    def __init__(self, agent, net, run, env, k, old_envs):
        if str(run.seed) == os.environ.get("SFJAX_TEST_FAIL_SEED"):
            raise RuntimeError(f"a failure of seed {run.seed}'s job")
        super().__init__(agent, net, run, env, k, old_envs)

    def run_chunk(self, ts):
        _kill("chunk")
        if os.environ.get("SFJAX_TEST_SLOW_COMPILE") and not _CALLS.get("slow"):
            _CALLS["slow"] = 1
            _slow_compile(os.environ["SFJAX_TEST_SLOW_COMPILE"])
        return super().run_chunk(ts)

    def final_test(self, ts, task):
        _kill("final")
        return super().final_test(ts, task)


def make_stage(agent, net, run, env, k, old_envs):
    return HookedStage(agent, net, run, env, k, old_envs)


def _slow_compile(mark: str):
    """An XLA compile of tens of seconds on a CPU (a long chain of unrolled ops); ``mark`` is
    created when the trace is done and XLA starts."""

    def f(x):
        for i in range(SLOW_OPS):
            x = jnp.sin(x * (1.0 + i * 1e-6)) + jnp.cos(x[::-1] + i)
        return x

    lowered = jax.jit(f).lower(jnp.zeros(64))
    open(mark, "w").close()
    lowered.compile()


SLOW_OPS = 2000  # on the 2-core CPU: a 3 s trace, then a compile of over 10 s


def _install_orbax_hooks():
    """In a subprocess: kill -9 inside orbax's write (SFJAX_TEST_KILL=orbax:N, its N-th JSON
    write) or before the manifest (manifest:N); a full disk at the N-th JSON write
    (SFJAX_TEST_ENOSPC=N)."""
    from orbax.checkpoint._src.handlers import json_checkpoint_handler as jh

    save_fn, enospc = jh.JsonCheckpointHandler._save_fn, os.environ.get("SFJAX_TEST_ENOSPC")

    async def hooked(self, x, directory):
        _kill("orbax")
        if enospc and _nth("enospc", f"enospc:{enospc}"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(directory / "metadata"))
        return await save_fn(self, x, directory)

    jh.JsonCheckpointHandler._save_fn = hooked
    write_manifest = checkpoints.write_manifest

    def hooked_manifest(step_dir):
        _kill("manifest")
        return write_manifest(step_dir)

    checkpoints.write_manifest = hooked_manifest


if os.environ.get("SFJAX_TEST_STUB_ENV"):  # a `python -m sfjax.train ... trainer=test_faults:...` subprocess
    _install_orbax_hooks()


# ---- helpers ------------------------------------------------------------------------------------

ONE = ["task=map1", "agent=sf_rl", "seed=1"] + TINY  # 8 chunks; checkpoints every 2, 2 kept
TWO = ["task=map1_to_map2", "agent=sf_rl_transfer", "seed=1"] + TINY


def _train(args, run_dir=None, **env) -> dict:
    """Popen's arguments for ``python -m sfjax.train ARGS`` with this module's trainer and hooks."""
    e = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([ROOT, os.path.join(ROOT, "tests")]),
        "SFJAX_TEST_STUB_ENV": "1",
        "JAX_PLATFORMS": "cpu",
        **env,
    }
    where = [f"hydra.run.dir={run_dir}"] if run_dir is not None else []
    cmd = [sys.executable, "-m", "sfjax.train", *args, "trainer=test_faults:make_stage", *where]
    return dict(args=cmd, cwd=ROOT, text=True, env=e)


def _cli(args, run_dir=None, timeout=300, **env):
    return subprocess.run(**_train(args, run_dir, **env), capture_output=True, timeout=timeout)


def _same_run(a, b):
    """Run directory b holds what uninterrupted run a holds: the rows (up to timing) and results."""
    ra, rb = (runlog.read_rows(os.path.join(d, runlog.METRICS)) for d in (a, b))
    assert runlog.strip_timing(ra) == runlog.strip_timing(rb)
    assert json.load(open(os.path.join(a, "results.json"))) == json.load(open(os.path.join(b, "results.json")))


def _clean(stderr: str):
    """No traceback, no orbax internals, no asyncio noise."""
    for bad in ("Traceback", "Event loop is closed", "orbax/", "absl"):
        assert bad not in stderr, stderr[-3000:]


def _steps(d) -> list[int]:
    return sorted(int(n) for n in os.listdir(d) if n.isdigit())


# ---- millisecond checks (default run) -------------------------------------------------------------


def test_disk_full_is_recognised_in_the_forms_orbax_raises():
    assert checkpoints.disk_full(OSError(errno.ENOSPC, "No space left on device"))
    assert checkpoints.disk_full(OSError(errno.EDQUOT, "Disk quota exceeded"))
    tensorstore = ValueError(
        'RESOURCE_EXHAUSTED: Error writing "w/0" in OCDBT database at local file "/x/": Failed to write 104228 '
        "bytes to file 14: No space left on device [os_error_code='28']"
    )
    assert checkpoints.disk_full(tensorstore)
    assert not checkpoints.disk_full(OSError(errno.EACCES, "Permission denied"))
    assert not checkpoints.disk_full(ValueError("OUT_OF_RANGE: Requested byte range [0, 2560) is not valid"))


def test_manifest_finds_truncation_changed_bytes_and_missing_files(tmp_path):
    d = tmp_path / "7"
    (d / "state" / "d").mkdir(parents=True)
    (d / "state" / "d" / "data").write_bytes(bytes(range(256)) * 8)
    (d / "meta").mkdir()
    (d / "meta" / "metadata").write_text('{"position": 7}')
    assert checkpoints.damage(str(d)) is None  # no manifest: nothing to check it by
    checkpoints.write_manifest(str(d))
    assert checkpoints.damage(str(d)) is None
    data = d / "state" / "d" / "data"
    raw = data.read_bytes()
    data.write_bytes(raw[:100])
    assert checkpoints.damage(str(d)) == "state/d/data has 100 bytes, 2048 were written"
    data.write_bytes(raw[:1000] + b"\xff" + raw[1001:])  # the same size
    assert checkpoints.damage(str(d)) == "state/d/data differs from what was written (CRC-32)"
    data.write_bytes(raw)
    (d / "meta" / "metadata").unlink()
    assert checkpoints.damage(str(d)) == "meta/metadata is missing"
    (d / checkpoints.MANIFEST).write_bytes(b"\x00{garbage")
    assert "sfjax-manifest.json is unreadable" in checkpoints.damage(str(d))


def test_nonfinite_members_need_updates_in_the_chunk():
    m = {"sf_td": [0.5, float("nan"), float("inf")], "chunk_updates": [4, 4, 4], "q_mean": [float("nan")] * 3}
    assert sorted(cli_loop.nonfinite_members(m, 3)) == [1, 2]  # q_mean is no loss
    m["chunk_updates"] = [4, 0, 4]  # no updates: NaN losses by design
    assert sorted(cli_loop.nonfinite_members(m, 3)) == [2]
    assert cli_loop.nonfinite_members({"loss": float("nan")}, 1) == {0: "loss nan"}


def test_the_stop_exit_codes_are_distinct():
    from sfjax import train

    codes = [2, cli_stop.STOPPED_RC, checkpoints.WRITE_FAILED_RC, train.FAILED_JOBS_RC]
    assert len(set(codes)) == len(codes) and 0 not in codes


# ---- kill -9, then resume ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def straight_cli(tmp_path_factory):
    """The uninterrupted CLI run of TWO (two stages)."""
    d = tmp_path_factory.mktemp("straight") / "run"
    p = _cli(TWO, d)
    assert p.returncode == 0, p.stderr[-3000:]
    return d


@pytest.mark.faults
@pytest.mark.parametrize(
    "kill",
    [
        "chunk:6",  # mid stage 0, a chunk after its last checkpoint
        "orbax:3",  # inside orbax's write of a checkpoint: a partial one left behind
        "manifest:4",  # a checkpoint written, its manifest not yet
        "final:1",  # stage 0's final test
        "chunk:10",  # mid stage 1, whose TrainState the restore must build
    ],
)
def test_kill_9_then_resume_equals_the_uninterrupted_run(tmp_path, straight_cli, kill):
    d = tmp_path / "run"
    p = _cli(TWO, d, SFJAX_TEST_KILL=kill)
    assert p.returncode == -signal.SIGKILL, p.stderr[-3000:]
    assert not os.path.exists(d / "results.json")
    p = _cli(TWO + ["resume=true"], d)
    assert p.returncode == 0, p.stderr[-3000:]
    _clean(p.stdout + p.stderr)
    _same_run(straight_cli, d)
    assert not glob.glob(str(d / "checkpoints" / "*orbax-checkpoint-tmp*"))  # the partial one removed


# ---- damaged checkpoints -------------------------------------------------------------------------


def _biggest_data(step):
    return max(glob.glob(os.path.join(step, "state", "ocdbt.process_0", "d", "*")), key=os.path.getsize)


def _truncate(step):
    f = _biggest_data(step)
    os.truncate(f, os.path.getsize(f) // 2)


def _flip(step):  # changed bytes, the same size
    f = _biggest_data(step)
    raw = bytearray(open(f, "rb").read())
    raw[len(raw) // 2] ^= 0xFF
    open(f, "wb").write(bytes(raw))


def _garbage(rel, keep_manifest=True):
    def damage(step):
        open(os.path.join(step, rel), "wb").write(b"\x00garbage{{\xff")
        if not keep_manifest:
            os.remove(os.path.join(step, checkpoints.MANIFEST))

    return damage


def _missing(step):
    os.remove(os.path.join(step, "state", "manifest.ocdbt"))


DAMAGES = {
    "truncated data file": _truncate,
    "changed data bytes": _flip,
    "garbage meta": _garbage("meta/metadata"),
    "garbage state metadata": _garbage("state/_METADATA"),
    "garbage orbax step metadata": _garbage("_CHECKPOINT_METADATA"),
    "garbage manifest": _garbage(checkpoints.MANIFEST),
    "missing file": _missing,
    "garbage meta, no manifest": _garbage("meta/metadata", keep_manifest=False),
}


@pytest.fixture(scope="module")
def straight_one(tmp_path_factory):
    CRASH.update(after=None, calls=0, signal_at=None)
    mp = pytest.MonkeyPatch()
    mp.setattr(cli_loop, "make_env", test_cli._stub_env)
    mp.setattr(cli_loop, "astar_test", test_cli._stub_astar)
    d = tmp_path_factory.mktemp("straight_one") / "run"
    rows = fake_run(d, ONE)
    mp.undo()
    return d, rows


@pytest.mark.faults
@pytest.mark.parametrize("kind", list(DAMAGES))
@pytest.mark.usefixtures("stub_env")
def test_a_damaged_newest_checkpoint_is_set_aside_and_the_run_resumes(tmp_path, straight_one, kind, caplog):
    d = tmp_path / "run"
    with pytest.raises(Crash):
        fake_run(d, ONE, crash_after=7)  # checkpoints after chunks 4 and 6 kept
    ck = d / "checkpoints"
    assert _steps(ck) == [4, 6]
    DAMAGES[kind](str(ck / "6"))
    damaged = {
        os.path.relpath(f, ck / "6"): open(f, "rb").read()
        for f in glob.glob(str(ck / "6" / "**"), recursive=True)
        if os.path.isfile(f)
    }
    with caplog.at_level("WARNING", logger="sfjax.train"):
        rows = fake_run(d, ONE + ["resume=true"])
    assert rows == straight_one[1]
    _same_run(straight_one[0], d)
    lines = [r.getMessage() for r in caplog.records if " is damaged (" in r.getMessage()]
    assert len(lines) == 1 and "checkpoint 6 of" in lines[0] and "checkpoints.damaged/6" in lines[0], lines
    aside = d / "checkpoints.damaged" / "6"  # renamed, every byte kept
    kept = {
        os.path.relpath(f, aside): open(f, "rb").read()
        for f in glob.glob(str(aside / "**"), recursive=True)
        if os.path.isfile(f)
    }
    assert kept == damaged


@pytest.mark.faults
@pytest.mark.usefixtures("stub_env")
def test_every_checkpoint_damaged_starts_over_keeping_them(tmp_path, straight_one, caplog):
    d = tmp_path / "run"
    with pytest.raises(Crash):
        fake_run(d, ONE, crash_after=7)
    for step in ("4", "6"):
        _truncate(str(d / "checkpoints" / step))
    with caplog.at_level("WARNING", logger="sfjax.train"):
        assert fake_run(d, ONE + ["resume=true"]) == straight_one[1]
    _same_run(straight_one[0], d)
    assert sorted(os.listdir(d / "checkpoints.damaged")) == ["4", "6"]
    assert len([r for r in caplog.records if " is damaged (" in r.getMessage()]) == 2


@pytest.mark.faults
def test_a_damaged_checkpoint_in_the_cli_is_one_line_and_no_traceback(tmp_path, straight_cli):
    d = tmp_path / "run"
    p = _cli(TWO, d, SFJAX_TEST_KILL="chunk:12")
    assert p.returncode == -signal.SIGKILL
    newest = str(max(_steps(d / "checkpoints")))
    _garbage("meta/metadata")(str(d / "checkpoints" / newest))
    _truncate(str(d / "checkpoints" / newest))
    p = _cli(TWO + ["resume=true"], d)
    assert p.returncode == 0, p.stderr[-3000:]
    out = p.stdout + p.stderr  # (Hydra's log lines go to stdout)
    _clean(out)
    assert len([line for line in out.splitlines() if " is damaged (" in line]) == 1, out
    _same_run(straight_cli, d)


# ---- a full disk --------------------------------------------------------------------------------


def _enospc_at(monkeypatch, n):
    """Orbax's N-th JSON write (a checkpoint's meta) raises ENOSPC, as a full disk does."""
    from orbax.checkpoint._src.handlers import json_checkpoint_handler as jh

    save_fn, calls = jh.JsonCheckpointHandler._save_fn, []

    async def full(self, x, directory):
        calls.append(1)
        if len(calls) == n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(directory / "metadata"))
        return await save_fn(self, x, directory)

    monkeypatch.setattr(jh.JsonCheckpointHandler, "_save_fn", full)


@pytest.mark.faults
@pytest.mark.usefixtures("stub_env")
def test_a_full_disk_stops_the_run_leaving_no_partial_checkpoint(tmp_path, straight_one, monkeypatch):
    d = tmp_path / "run"
    _enospc_at(monkeypatch, 3)  # the third checkpoint (chunk 6)
    with pytest.raises(checkpoints.WriteFailed, match=r"checkpoint 6 of .* could not be written: no space left"):
        fake_run(d, ONE)
    monkeypatch.undo()
    assert sorted(os.listdir(d / "checkpoints")) == ["2", "4"]  # nothing of checkpoint 6
    assert fake_run(d, ONE + ["resume=true"]) == straight_one[1]  # space is back
    _same_run(straight_one[0], d)


@pytest.mark.faults
def test_a_full_disk_in_the_cli_exits_4_with_one_line(tmp_path, straight_cli):
    d = tmp_path / "run"
    p = _cli(TWO, d, SFJAX_TEST_ENOSPC="3")
    assert p.returncode == checkpoints.WRITE_FAILED_RC, p.stderr[-3000:]
    _clean(p.stdout + p.stderr)
    errors = [line for line in p.stderr.splitlines() if line.startswith("sfjax.train: error:")]
    assert len(errors) == 1 and "could not be written: no space left on device" in errors[0], p.stderr
    assert not glob.glob(str(d / "checkpoints" / "*orbax-checkpoint-tmp*"))
    p = _cli(TWO + ["resume=true"], d)
    assert p.returncode == 0, p.stderr[-3000:]
    _same_run(straight_cli, d)


# ---- signals --------------------------------------------------------------------------------------


def _start(args, run_dir, **env):
    return subprocess.Popen(**_train(args, run_dir, **env), stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_for(path, p, timeout=240):
    t0 = time.monotonic()
    while not os.path.exists(path):
        assert p.poll() is None, p.communicate()[1][-3000:]
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


@pytest.mark.faults
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_during_a_compile_stops_within_seconds_and_resumes(tmp_path, straight_cli, sig):
    d, mark = tmp_path / "run", tmp_path / "compiling"
    p = _start(TWO, d, SFJAX_TEST_SLOW_COMPILE=str(mark))
    _wait_for(mark, p)
    time.sleep(0.5)  # well inside XLA
    t0 = time.monotonic()
    p.send_signal(sig)
    out, err = p.communicate(timeout=120)
    latency = time.monotonic() - t0
    assert p.returncode == cli_stop.STOPPED_RC, err[-3000:]
    assert latency < cli_stop.StopRequest.WAIT + 3, latency
    assert (
        f"{signal.Signals(sig).name}: {d} stopped in stage 0 (map1; stages 0..1) at env step 0" in err
        and "resume=true" in err
    ), err
    _clean(out + err)
    p = _cli(TWO + ["resume=true"], d)  # compiles again
    assert p.returncode == 0, p.stderr[-3000:]
    _same_run(straight_cli, d)


@pytest.mark.faults
def test_a_signal_during_start_up_stops_within_seconds(tmp_path):
    d = tmp_path / "run"
    p = _start(TWO, d)
    _wait_for(d / ".hydra", p)  # Hydra has composed the job; the loop has not started
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == cli_stop.STOPPED_RC, err[-3000:]
    assert time.monotonic() - t0 < cli_stop.StopRequest.WAIT + 3
    assert "SIGTERM" in err and "resume=true" in err, err
    _clean(out + err)


# ---- a member going non-finite ----------------------------------------------------------------


INJECT: dict = {"member": None, "chunk": None}


class SeedStage(FakeStage):
    """FakeStage with one state per vmapped seed (w [S, 4]) and per-seed losses; INJECT puts a NaN
    into one member's weights before a chunk."""

    def init(self, rng, prev):
        ts = super().init(rng, prev)
        S = self.run.num_seeds
        w = ts["w"] + jnp.arange(S, dtype=jnp.float32)[:, None] * 0.1 if ts["w"].ndim == 1 else ts["w"]
        return {**ts, "w": w}

    def _chunk_impl(self, ts):
        rng, k = jax.random.split(ts["rng"])
        w = 0.8 * ts["w"] + 0.2 * jax.random.normal(k, ts["w"].shape)
        steps = ts["steps"] + self.run.chunk_steps
        S = self.run.num_seeds
        return {**ts, "w": w, "rng": rng, "steps": steps}, {
            "loss": jnp.sum(w**2, axis=-1),
            "updates": steps // 4,
            "chunk_updates": jnp.full((S,), self.run.chunk_steps // 4),
            "q_mean": jnp.mean(w, axis=-1),
        }

    def run_chunk(self, ts):
        CRASH["calls"] += 1
        if INJECT["member"] is not None and CRASH["calls"] == INJECT["chunk"]:
            ts = {**ts, "w": ts["w"].at[INJECT["member"]].set(jnp.nan)}
        return self._chunk(ts)

    def evaluate(self, ts, rng, task):
        x = jnp.tanh(ts["w"].sum(-1)) - 0.1 * task
        return {"reward_mean": np.asarray(x), "episodes": np.full(self.run.num_seeds, 8)}

    def final_test(self, ts, task):
        n = self.run.final_test_episodes
        x = np.asarray(jnp.tanh(ts["w"].sum(-1)))
        return [dict(successes=int(n * (v > 0)), episodes=n, reward_mean=float(v)) for v in x]


@pytest.mark.faults
@pytest.mark.usefixtures("stub_env")
def test_a_non_finite_member_is_marked_failed_and_the_others_are_untouched(tmp_path, caplog):
    over = ["task=map1_to_map2", "agent=sf_rl_transfer", "seed=4", "run.num_seeds=3"] + TINY
    INJECT.update(member=None, chunk=None)
    CRASH.update(calls=0)
    clean = fake_run(tmp_path / "a", over, make_stage=lambda *a: SeedStage(*a))
    INJECT.update(member=1, chunk=3)  # seed 5, stage 0's third chunk
    CRASH.update(calls=0)
    try:
        with caplog.at_level("WARNING", logger="sfjax.train"):
            hurt = fake_run(tmp_path / "b", over, make_stage=lambda *a: SeedStage(*a))
    finally:
        INJECT.update(member=None, chunk=None)
    lines = [r.getMessage() for r in caplog.records if "non-finite" in r.getMessage()]
    assert len(lines) == 1 and lines[0].startswith("seed 5: non-finite loss") and "env step 750" in lines[0], lines
    assert json.load(open(tmp_path / "b" / "results.json")) == hurt
    for a, b in zip(clean, hurt):
        if b["seed"] == 5 and b["method"] != "astar":
            assert b["status"] == "failed: non-finite loss nan in stage 0 (map1; stages 0..1) at env step 750"
            assert b["successes"] is None and b["reward_mean"] is None
        else:
            assert a == b and "status" not in b  # the other members: their own numbers
    rows = runlog.read_rows(tmp_path / "b" / "metrics.jsonl")
    train = [r for r in rows if r["event"] == "train"]
    assert all(r["loss"][1] is None for r in train[2:]) and all(None not in r["loss"][::2] for r in train)
    clean_rows = runlog.read_rows(tmp_path / "a" / "metrics.jsonl")
    for ra, rb in zip(runlog.strip_timing(clean_rows), runlog.strip_timing(rows)):
        for key, v in rb.items():
            if isinstance(v, list) and len(v) == 3:
                assert [v[0], v[2]] == [ra[key][0], ra[key][2]]


REAL_TINY = [
    "task=map1",
    "agent=dqn",
    "seed=0",
    "run.num_seeds=2",
    "preset=cpu",
    "env.image_size=16",
    "env.step_limit=20",
    "run.num_envs=2",
    "run.chunk_steps=20",
    "run.steps_per_stage=80",
    "run.eval_every=40",
    "run.eval_steps=20",
    "run.eval_envs=2",
    "run.final_test_episodes=3",
    "agent.learning_starts=10",
    "agent.update_every=2",
    "agent.batch_size=8",
    "agent.replay_capacity=64",
    "checkpoint.every_chunks=1",
    "log.progress=false",
    "log.plots=false",
    "log.tensorboard=false",
]


@pytest.mark.slow  # the real trainer's compile: minutes on a CPU (the fake one above is in the faults tier)
def test_a_real_member_with_a_huge_lr_fails_alone(tmp_path, caplog):
    """The real trainer, two vmapped seeds, seed 1 with lr 1e30: its losses and parameters go
    non-finite; seed 0's rows and results are those of the run where both are healthy."""
    trainer = pytest.importorskip("sfjax.agent.trainer")
    stages = {}

    def factory(lr1):
        def make(agent, net, run, env, k, old_envs):
            if k not in stages:  # one compile for both runs
                stages[k] = trainer.make_stage(agent, net, run, env, k, old_envs)
            st = stages[k]
            return types.SimpleNamespace(
                init=lambda rng, prev: st.init(rng, prev, hparams={"lr": [agent.lr, lr1 or agent.lr]}),
                evaluate=st.evaluate,
                final_test=st.final_test,
                env_steps=st.env_steps,
                run_chunk=st.run_chunk,
                learner=st.learner,
            )

        return make

    healthy = fake_run(tmp_path / "a", REAL_TINY, make_stage=factory(None))
    with caplog.at_level("WARNING", logger="sfjax.train"):
        hurt = fake_run(tmp_path / "b", REAL_TINY, make_stage=factory(1e30))
    lines = [r.getMessage() for r in caplog.records if "non-finite" in r.getMessage()]
    assert len(lines) == 1 and lines[0].startswith("seed 1: non-finite"), lines
    (bad,) = [r for r in hurt if r["method"] == "dqn" and r["seed"] == 1]
    assert bad["status"].startswith("failed: non-finite") and bad["reward_mean"] is None
    assert [r for r in hurt if r["seed"] == 0] == [r for r in healthy if r["seed"] == 0]
    assert all("status" not in r for r in healthy)
    a, b = (runlog.strip_timing(runlog.read_rows(tmp_path / d / "metrics.jsonl")) for d in "ab")
    for ra, rb in zip(a, b):
        assert {k: v[0] for k, v in ra.items() if isinstance(v, list)} == {
            k: v[0] for k, v in rb.items() if isinstance(v, list)
        }


# ---- sweeps --------------------------------------------------------------------------------------


@pytest.mark.faults
def test_a_failing_sweep_job_does_not_stop_the_others(tmp_path):
    sweep = tmp_path / "sweep"
    args = ["-m", "task=map1", "agent=sf_rl", "seed=0,1,2", *TINY, f"hydra.sweep.dir={sweep}"]
    p = _cli(args, timeout=600, SFJAX_TEST_FAIL_SEED="1")
    from sfjax import report, train

    assert p.returncode == train.FAILED_JOBS_RC, p.stderr[-3000:]
    runs = report.find_runs(sweep)
    done = [r for r in runs if os.path.exists(os.path.join(r, "results.json"))]
    assert sorted(json.load(open(os.path.join(r, "results.json")))[1]["seed"] for r in done) == [0, 2]
    (failed_dir,) = set(runs) - set(done)
    assert "RuntimeError: a failure of seed 1's job" in open(os.path.join(failed_dir, "traceback.txt")).read()
    out = p.stdout + p.stderr
    failed = [line for line in out.splitlines() if "failed: RuntimeError: a failure of seed 1's job" in line]
    assert len(failed) == 1 and "traceback.txt" in failed[0], out[-3000:]
    assert "1 job(s) of the sweep failed" in p.stderr
    _clean(out)


# ---- layouts and the viewer ---------------------------------------------------------------------


@pytest.mark.faults
def test_fuzzed_layout_files_raise_nothing_but_layout_errors(tmp_path):
    hypothesis = pytest.importorskip("hypothesis")
    st = hypothesis.strategies
    cells = st.sampled_from(list("#.GSab ") + ["\t", "\x00", "é", "\r"])
    grids = st.lists(st.text(cells, min_size=0, max_size=9), min_size=0, max_size=7).map("\n".join)
    keys = st.sampled_from(list(layout_lib.HEADER_KEYS) + ["bogus", "", "step limit"])
    values = st.one_of(
        st.sampled_from(["0", "-1", "1e9", "nan", "inf", "1.5", "200", "gray", "depth", "", "9" * 5000]), st.text()
    )
    headers = st.lists(st.tuples(keys, values).map(lambda kv: f";@ {kv[0]}: {kv[1]}"), max_size=3).map("\n".join)
    texts = st.tuples(headers, grids).map("\n".join)
    path = tmp_path / "fuzz.txt"

    def check(raw: bytes):
        path.write_bytes(raw)
        try:
            layout_lib.load(str(path))
        except layout_lib.LayoutError as e:
            assert str(path) in str(e) and "\n" not in str(e).strip(), str(e)

    @hypothesis.settings(max_examples=400, deadline=None, database=None)
    @hypothesis.given(texts)
    def text_files(text):
        check(text.encode("utf-8"))

    @hypothesis.settings(max_examples=200, deadline=None, database=None)
    @hypothesis.given(st.binary(max_size=200))
    def byte_files(raw):
        check(raw)

    text_files()
    byte_files()


@pytest.mark.faults
def test_viewer_bad_map_is_one_line_and_a_layout_file_is_drawn_into_outdir(tmp_path):
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu", "MPLBACKEND": "Agg"}
    viewer = [sys.executable, "-m", "sfjax.mazes.viewer"]
    bad = tmp_path / "bad.txt"
    bad.write_text("#####\n#.G.#\n#..@#\n#####\n")
    for arg, says in ((str(bad), f"{bad}:3:4: unknown character '@'"), ("map99", "unknown layout 'map99'")):
        p = subprocess.run([*viewer, str(tmp_path / "out"), arg], capture_output=True, text=True, env=env, timeout=120)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and says in p.stderr, p.stderr
    good = tmp_path / "in" / "mine.txt"
    good.parent.mkdir()
    good.write_text("#####\n#.G.#\n#...#\n#####\n")
    p = subprocess.run(
        [*viewer, str(tmp_path / "out"), str(good)], capture_output=True, text=True, env=env, timeout=120
    )
    assert p.returncode == 0, p.stderr
    assert os.listdir(tmp_path / "out") == ["mine.png"] and os.listdir(good.parent) == ["mine.txt"]
    p = subprocess.run([*viewer, "-h"], capture_output=True, text=True, env=env, timeout=120)
    usage = " ".join(p.stdout.split())
    assert "[maps ...]" in usage and "optional: registered map names or layout files" in usage, p.stdout


# ---- bad env and CLI input -----------------------------------------------------------------------


@pytest.mark.faults
def test_fuzzed_override_values_are_refused_as_config_errors():
    hypothesis = pytest.importorskip("hypothesis")
    st = hypothesis.strategies
    from sfjax.cli import compose as cli

    keys = st.sampled_from(
        ["agent.lr", "agent.gamma", "agent.batch_size", "env.step_limit", "env.image_size", "run.chunk_steps"]
    )
    values = st.one_of(
        st.sampled_from(["0", "-1", "nan", "inf", "1e400", "[]", "{}", "null", "'x'", "1/0", "", "true"]),
        st.text(st.characters(blacklist_categories=("Cs",)), max_size=8),
    )

    @hypothesis.settings(max_examples=60, deadline=None, database=None)
    @hypothesis.given(keys, values)
    def one(key, value):
        try:
            cli.check_overrides([f"{key}={value}"], multirun=False)
            cli.build(cli.compose(["task=map1", f"{key}={value}"]))
        except cli.ConfigError as e:
            assert "\n" not in str(e).strip()

    one()


@pytest.mark.faults
def test_bad_env_arguments_are_one_valueerror_naming_the_key():
    from sfjax.mazes import make_env

    for kwargs, says in (
        ({"step_limit": 0}, "step_limit"),
        ({"image_size": -3}, "image_size"),
        ({"obs": "sonar"}, "obs"),
        ({"bogus_key": 1}, "bogus_key"),
    ):
        with pytest.raises((ValueError, TypeError), match=says):
            make_env("map1", **kwargs)


@pytest.mark.faults
def test_a_really_full_disk_on_a_small_tmpfs(tmp_path):
    """Orbax's own ENOSPC (tensorstore's error) on a 1 MiB tmpfs, then the space back (remount)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        ck = checkpoints.Checkpoints(mnt / "checkpoints")
        ck.save(1, {"w": jnp.arange(1000.0)}, {"position": 1})
        with pytest.raises(checkpoints.WriteFailed, match="checkpoint 2 of .* could not be written: no space left"):
            ck.save(2, {"w": jnp.arange(400_000.0)}, {"position": 2})  # 1.6 MB
        ck.close()
        assert os.listdir(mnt / "checkpoints") == ["1"]
        subprocess.run(["mount", "-o", "remount,size=8m", str(mnt)], check=True)
        ck = checkpoints.Checkpoints(mnt / "checkpoints", verify=True)
        assert ck.set_aside == [] and ck.latest() == 1
        np.testing.assert_array_equal(ck.restore(1, {"w": jnp.zeros(1000)})["w"], np.arange(1000.0))
        ck.save(2, {"w": jnp.arange(400_000.0)}, {"position": 2})
        assert ck.all() == [1, 2]
        ck.close()
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
