"""The stage / chunk loop of one run: its rows (metrics.jsonl, TensorBoard), checkpoints and results.

    for k, map in enumerate(task.stages):
        stage = make_stage(agent, net, run, env_k, k, envs_before_k)
        ts = stage.init(key(0, k), ts_of_stage_k-1)
        A* test of map k; a test on every task i <= k at env step 0
        while stage.env_steps(ts) < steps_of_stage(run, k):
            ts, m = stage.run_chunk(ts)            # a row of metrics.jsonl per chunk
            every run.eval_every steps: the tests of tasks 0..k
            every checkpoint.every_chunks chunks: an orbax checkpoint
        stage.final_test(ts, i) for i <= k;  the policy export (RUN_DIR/policy/stage<k>);  a checkpoint
    results.json (Table 1 rows)

Every row written goes to ``progress_fn(total_env_steps, row)`` too, and so do the markers
``{"event": "start", "total": ..., "total_env_steps": ...}``, ``{"event": "stage_end", "stage": k}``
and ``{"event": "end", "results": path}``: what is shown (bar, log lines, plots) is the caller's.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Callable

import numpy as np

from sfjax import members as M, report, runlog
from sfjax.agent import config as C
from sfjax.agent.stage import AbstractState, OldTaskEqs, TestEpsilon, WeightCopy
from sfjax.cli.compile_ahead import BackgroundCompiler
from sfjax.cli.compose import ConfigError, Setup
from sfjax.cli.memory import check_state_memory
from sfjax.cli.stop import StopRequest

log = logging.getLogger("sfjax.train")

_ENVS: dict = {}
_ASTAR: dict = {}


def make_env(source: str, overrides: dict):
    """``sfjax.make_env(source, **overrides)``, one per process for the same arguments (a sweep's
    jobs in one process share envs and their compiled programs)."""
    key = (source, tuple(sorted((k, repr(v)) for k, v in overrides.items())))
    if key not in _ENVS:
        from sfjax.mazes import make_env as make

        _ENVS[key] = make(source, **overrides)
    return _ENVS[key]


def astar_test(env, test_seed: int, episodes: int) -> dict:
    """The A* row: ``rollout.evaluate(env, astar_policy(env), PRNGKey(test_seed), episodes)``,
    the same starts as ``Stage.final_test``."""
    key = (id(env), test_seed, episodes)
    if key not in _ASTAR:
        import jax

        from sfjax.mazes import rollout

        policy = rollout.astar_policy(env)
        fn = jax.jit(lambda r: rollout.evaluate(env, policy, r, episodes))
        _ASTAR[key] = (env, fn(jax.random.PRNGKey(test_seed)).summary())
    return dict(_ASTAR[key][1])


def _meta() -> dict:
    """The loop's position, saved with every checkpoint."""
    return dict(
        position=0,
        stage=0,
        chunk=0,
        stage_done=False,
        steps_before=0,
        env_steps=0,
        next_eval=0,
        updates=0,
        metrics_bytes=0,
        wall_time=0.0,
        finished=False,
        failed={},  # member index (str) -> what went non-finite where: a failed member of the program
    )


LOSS_KEYS = ("sf_td", "reward_loss", "dqn", "ce", "loss")  # the trainers' losses (SF-RL, DQN, supervised)


def nonfinite_members(m: dict, num_seeds: int) -> dict[int, str]:
    """{member index: the loss} of the members whose chunk losses are NaN or inf although they
    made updates in the chunk (a chunk without updates has NaN losses by design)."""
    updates = np.broadcast_to(np.asarray(m.get("chunk_updates", 1)).reshape(-1), (num_seeds,))
    out: dict[int, str] = {}
    for key in LOSS_KEYS:
        if key in m:
            v = np.broadcast_to(np.asarray(m[key], np.float64).reshape(-1), (num_seeds,))
            for i in np.flatnonzero(~np.isfinite(v) & (updates > 0)):
                out.setdefault(int(i), f"{key} {v[i]}")
    return out


class Loop:
    """The stage / chunk loop of one run, with its log, checkpoints and results."""

    def __init__(self, setup: Setup, make_stage: Callable, run_dir: str, progress_fn: Callable | None = None):
        self.s, self.make_stage, self.dir = setup, make_stage, run_dir
        self.progress = progress_fn or (lambda step, row: None)
        self.K = len(setup.maps)
        self._envs: dict = {}
        self._finite_fn = None
        self._meta_ref = None  # the loop's meta (its failed members)

    # -- pieces
    def env(self, k: int):
        if k not in self._envs:
            self._envs[k] = make_env(self.s.sources[k], self.s.env_overrides[k])
        return self._envs[k]

    def stage(self, k: int):
        s = self.s
        kw = {"devices": self.devices()} if self.devices() > 1 else {}  # sharded members (sweep.devices)
        stage = self.make_stage(s.agent, s.net, s.stage_run(), self.env(k), k, [self.env(i) for i in range(k)], **kw)
        check_state_memory(stage, k, s)
        return stage

    def devices(self) -> int:
        """sweep.devices as a count: "all" is every local device (the member count must divide)."""
        n = self.s.devices
        if n == "all":
            import jax

            n = jax.local_device_count()
            if len(self.members()) % n:
                raise ConfigError(
                    f"sweep.devices=all: {len(self.members())} member(s) do not split evenly over this host's "
                    f"{n} devices; use a member count divisible by {n} or sweep.devices=<a divisor>"
                )
        return n

    def members(self):
        """The program's members (sfjax.members.Member): sweep points x seeds."""
        return self.s.members or M.expand({}, self.s.run.seed, self.s.run.num_seeds)

    def init(self, stage, k: int, prev):
        """Stage k's TrainState; a sweep's members get their points' values (``Stage.init`` hparams)."""
        members = self.members()
        if not any(m.hparams for m in members):
            return stage.init(self.key(0, k), prev)
        keys = sorted({key for m in members for key in m.hparams})
        hp = {key.split(".", 1)[1]: [m.hparams[key] for m in members] for key in keys}
        if len(members) == 1:  # one point, one seed: scalars (a one-member state has no member axis)
            hp = {key: v[0] for key, v in hp.items()}
        return stage.init(self.key(0, k), prev, hparams=hp)

    def key(self, *path: int):
        """The key of ``path`` (0, k: stage k's init; 1, k, env_steps, task: a periodic test).

        With ``run.num_seeds = S > 1`` it is [S] keys, one per vmapped seed, and seed i's is the
        key a ``seed=run.seed+i run.num_seeds=1`` run makes: a seed's label in ``results.json``
        names one run, whichever sweep it was vmapped in (seed=0 with 3 seeds and seed=1 with 3
        share seeds 1 and 2; seed 4 of seed=3 with 3 is ``seed=4`` alone, up to vmap's rounding).
        Runs before 2026-12-24 split one key into the seeds', so their labels did not: a seed's
        run there is reproduced by its sweep's own command at its commit. The supervised learner's
        labelled set is one for all vmapped seeds (made from run.seed).
        """
        import jax
        import jax.numpy as jnp

        def one(seed):
            key = jax.random.PRNGKey(seed)
            for p in path:
                key = jax.random.fold_in(key, p)
            return key

        if len(self.members()) == 1:
            return one(self.s.run.seed)
        return jnp.stack([one(seed) for seed in self.seeds()])

    def tasks(self, k: int) -> list[int]:
        """Tasks tested in stage k: all i <= k, or only k for agents that restart every stage."""
        return list(range(k + 1)) if self.s.agent.transfer != "none" else [k]

    def where(self, k: int) -> tuple[str, str | None]:
        """(pretrain_map, transfer_map) of the Table 1 rows written at the end of stage k."""
        m = self.s.maps
        if self.s.agent.transfer == "none":
            return m[k], None
        return m[0], (m[k] if k > 0 else None)

    def seeds(self) -> list[int]:
        """Each member's seed (a sweep's points repeat the seeds)."""
        return [m.seed for m in self.members()]

    def per_seed(self, row) -> list[dict]:
        """A final_test result as one dict per vmapped seed."""
        if isinstance(row, (list, tuple)):
            return [runlog.to_jsonable(r) for r in row]
        row = runlog.to_jsonable(dict(row))
        n = len(self.members())
        if n == 1:
            return [{k: (v[0] if isinstance(v, list) and len(v) == 1 else v) for k, v in row.items()}]
        return [{k: (v[i] if isinstance(v, list) else v) for k, v in row.items()} for i in range(n)]

    def template(self, stage, k: int, how: str):
        """A TrainState of stage k's structure to restore into: the Stage's ``abstract_state()``
        ('abstract'), else ``init(key, None)`` ('init'), else (a transfer stage that needs
        ``prev``) the states of stages 0..k built in turn ('chain')."""
        if how == "abstract":
            return stage.abstract_state()
        if how == "init":
            return stage.init(self.key(0, k), None)
        prev = None
        for j in range(k + 1):
            prev = (stage if j == k else self.stage(j)).init(self.key(0, j), prev)
        return prev

    def restore(self, ckpts, pos, stage, k):
        """Checkpoint ``pos`` as stage k's TrainState, into the first template that fits."""
        errors = []
        ways = ["abstract"] if isinstance(stage, AbstractState) else []
        if isinstance(stage, WeightCopy) and stage.learner.copy_dtype is not None:
            ways.append("without_copy")  # saved before agent.weight_copy existed: the copy is rebuilt
        for how in ways + ["init"] + (["chain"] if k > 0 else []):
            try:
                if how == "without_copy":
                    ts = stage.learner.kept(ckpts.restore(pos, stage.abstract_state_without_copy()))
                    log.info("resume: checkpoint %d holds no working copy of the weights; made from them", pos)
                    return ts
                return ckpts.restore(pos, self.template(stage, k, how))
            except Exception as e:  # a template of another structure: try the next
                errors.append(f"{how}: {type(e).__name__}: {e}")
        raise RuntimeError(
            f"cannot restore checkpoint {pos} of {self.dir} into stage {k}'s TrainState: " + " | ".join(errors)
        )

    # -- the loop
    def _resume(self, ckpts, meta) -> tuple:
        """(k, ts, prev, stage, checkpoint) to go on from the run's latest one; cuts metrics.jsonl back
        to that checkpoint's rows (the rows after it are moved aside: they are written again)."""
        s, K = self.s, self.K
        pos = ckpts.latest()
        if pos is not None:
            meta.update(ckpts.meta(pos))
            log.info(
                "resuming %s from checkpoint %d: stage %d (%s), env step %d%s",
                self.dir,
                pos,
                meta["stage"],
                s.maps[meta["stage"]],
                meta["env_steps"],
                " (run finished)" if meta["finished"] else " (stage finished)" if meta["stage_done"] else "",
            )
            if meta["stage_done"]:
                meta["steps_before"] += meta["env_steps"]
                meta["env_steps"] = 0
        metrics = os.path.join(self.dir, runlog.METRICS)
        if os.path.exists(metrics):
            orphan = runlog.truncate(metrics, meta["metrics_bytes"])
            if orphan:
                log.info("resume: rows after the checkpoint moved to %s (they are written again)", orphan)
        if pos is None:
            log.info("resume: %s has no checkpoint yet; starting from the beginning", self.dir)
            return 0, None, None, None, None
        if meta["finished"]:
            return K, None, None, None, pos  # nothing to train: rewrite the results
        k = meta["stage"]
        stage = self.stage(k)
        ts = self.restore(ckpts, pos, stage, k)
        if meta["stage_done"]:
            return k + 1, None, ts, None, pos
        return k, ts, None, stage, pos

    def run(self, resume: bool) -> list[dict]:
        from sfjax.checkpoints import Checkpoints

        s, K, run = self.s, self.K, self.s.run
        ckpts = Checkpoints(os.path.join(self.dir, "checkpoints"), keep=s.checkpoint.keep, verify=resume)
        for pos, why, dest in ckpts.set_aside:
            log.warning("resume: checkpoint %d of %s is damaged (%s); set aside as %s", pos, self.dir, why, dest)
        meta = self._meta_ref = _meta()
        k, ts, prev, stage, pos = self._resume(ckpts, meta) if resume else (0, None, None, None, None)
        total_done = meta["steps_before"] + meta["env_steps"]
        self._rows = runlog.read_rows(os.path.join(self.dir, runlog.METRICS))
        self._clock = runlog.Clock(meta["wall_time"])
        self._rlog = runlog.RunLog(
            self.dir,
            tensorboard=s.log.tensorboard,
            purge_step=total_done + 1 if pos is not None else None,
            wandb=self._wandb_args() if s.log.wandb else None,
        )
        total = sum(C.steps_of_stage(run, i) for i in range(K))
        self.progress(total_done, dict(event="start", total=total, total_env_steps=total_done))
        own_stop = StopRequest.active() is None  # else the command line's, for the whole process
        stop = self._stop = StopRequest.active() or StopRequest()
        stop.run_dir, stop.unsaved = self.dir, False
        compiler = BackgroundCompiler(run.background_compile)
        prefetched: dict = {}  # stage k -> its Stage, made and queued for compiling while k - 1 trains
        try:
            if own_stop:
                stop.install()
            while k < K:
                stop.check(self.dir, f"before {self._stage_name(k)}")
                stop.where = f"at the start of {self._stage_name(k)}"
                if stage is None:
                    stage = prefetched.pop(k, None) or self.stage(k)
                new_stage = ts is None  # else a stage restored from a checkpoint
                if new_stage:
                    ts = self.init(stage, k, prev)
                    prev = None
                    meta.update(stage=k, chunk=0, stage_done=False, env_steps=0, updates=0, next_eval=run.eval_every)
                compiler.submit(stage, ts, self.tasks(k), k)
                if compiler.enabled and k + 1 < K and k + 1 not in prefetched:
                    prefetched[k + 1] = self.prefetch(compiler, k + 1)
                if new_stage:
                    compiler.wait(k, "astar", cancel_pending=True)  # prefetched, or computed here
                    self._astar(k, meta)
                    compiler.wait(k, "eval")
                    self._evaluate(stage, ts, k, meta)
                compiler.wait(k, "chunk")
                ts = self._train(stage, ts, k, meta, ckpts, compiler, stop)
                stop.where = f"in the final tests of {self._stage_name(k)}"
                compiler.wait(k)  # the final tests' (and any part a restored stage did not run)
                for i in self.tasks(k):
                    self._final_test(stage, ts, k, i, meta)
                self._export(ts, k)  # before the checkpoint: a run resumed after it has the export
                self._media(ts, k, meta)
                meta["position"] += 1
                meta["stage_done"] = True
                meta["finished"] = k == K - 1
                self._save(ckpts, ts, meta)
                self.progress(meta["steps_before"] + meta["env_steps"], dict(event="stage_end", stage=k))
                meta["steps_before"] += meta["env_steps"]
                meta["env_steps"] = 0
                prev, ts, stage, k = ts, None, None, k + 1
        finally:
            compiler.close()
            if own_stop:
                stop.restore()
            stop.run_dir, stop.where = None, "between runs"
            self._rlog.close()
            ckpts.close()
        path = report.write_results(self.dir, self._rows)
        self.progress(meta["steps_before"], dict(event="end", results=path))
        return report.results(self._rows)

    def _train(self, stage, ts, k, meta, ckpts, compiler, stop):
        """Stage k's chunks up to its env steps, with the periodic tests and checkpoints."""
        s, run = self.s, self.s.run
        steps, n_k = int(stage.env_steps(ts)), C.steps_of_stage(run, k)
        if 0 < steps and steps >= meta["next_eval"]:  # a checkpoint written before its test (a signal)
            compiler.wait(k, "eval")
            self._evaluate(stage, ts, k, meta)
            meta["next_eval"] = (steps // run.eval_every + 1) * run.eval_every
        while steps < n_k:
            stop.where = f"in {self._stage_name(k)} at env step {steps}"
            t0 = time.monotonic()
            ts, m = stage.run_chunk(ts)
            stop.unsaved = True
            new = int(stage.env_steps(ts))
            dt = time.monotonic() - t0
            self._check_members(ts, dict(m), k, new, meta)
            m = runlog.to_jsonable(dict(m))
            meta["chunk"] += 1
            meta["position"] += 1
            meta["env_steps"] = new
            if "updates" in m:
                meta["updates"] = m.pop("updates")
            rate = (new - steps) / dt if dt > 0 else None
            row = dict(event="train", stage=k, map=s.maps[k], chunk=meta["chunk"], **self._at(meta))
            self._write(dict(**row, steps_per_sec=rate), m)
            steps = new
            where = f"in {self._stage_name(k)} at env step {steps}"
            if stop.signum is not None:  # at once, before the test due (the resume runs it first)
                self._save(ckpts, ts, meta)
                stop.check(self.dir, where)
            if steps >= meta["next_eval"]:
                compiler.wait(k, "eval")
                self._evaluate(stage, ts, k, meta)
                meta["next_eval"] = (steps // run.eval_every + 1) * run.eval_every
            # the stage's last chunk too: its final tests may then be abandoned on a signal
            if meta["chunk"] % s.checkpoint.every_chunks == 0 or steps >= n_k or stop.signum is not None:
                self._save(ckpts, ts, meta)
            stop.check(self.dir, where)
        return ts

    def _check_members(self, ts, m, k, steps, meta) -> None:
        """Mark the members (vmapped seeds) whose losses or parameters went non-finite in this
        chunk as failed: one line each; their later metrics are masked and their results rows
        say ``status`` (the other members train on, untouched: vmap keeps them apart)."""
        members = self.members()
        bad = nonfinite_members(m, len(members))
        finite = self._params_finite(ts)
        if finite is not None:
            for i in np.flatnonzero(~finite):
                bad.setdefault(int(i), "parameters")
        for i, what in sorted(bad.items()):
            if str(i) in meta["failed"]:
                continue
            hp = members[i].hparams
            label = f"seed {members[i].seed}" + (f" (member {i}: {M.label(hp)})" if hp else "")
            where = f"in {self._stage_name(k)} at env step {steps}"
            meta["failed"][str(i)] = f"failed: non-finite {what} {where}"
            log.warning(
                "%s: non-finite %s %s: marked failed (results.json status); its later metrics are masked, "
                "the other members train on",
                label,
                what,
                where,
            )

    def _params_finite(self, ts):
        """bool [members]: whether every floating parameter of each member is finite (None for
        a state without ``params``)."""
        params = getattr(ts, "params", None)
        if params is None:
            return None
        if self._finite_fn is None:
            import jax
            import jax.numpy as jnp

            S = len(self.members())

            def finite(p):
                ok = jnp.ones((S,), bool)
                for x in jax.tree.leaves(p):
                    if jnp.issubdtype(x.dtype, jnp.inexact) and x.size:
                        ok &= jnp.all(jnp.isfinite(x.reshape((S, -1))), axis=1)
                return ok

            self._finite_fn = jax.jit(finite)
        return np.asarray(self._finite_fn(params))

    def _masked(self, extra: dict) -> dict:
        """The trainer's numbers of a row with the failed members' entries None."""
        failed = self._failed_members()
        if not failed:
            return extra
        S = len(self.members())
        out = {}
        for key, v in extra.items():
            if isinstance(v, list) and len(v) == S:
                v = [None if i in failed else x for i, x in enumerate(v)]
            elif S == 1 and isinstance(v, (int, float)) and not isinstance(v, bool):
                v = None
            out[key] = v
        return out

    def _failed_members(self) -> set[int]:
        failed = self._meta_ref.get("failed", {}) if self._meta_ref is not None else {}
        return {int(i) for i in failed}

    def _stage_name(self, k: int) -> str:
        return f"stage {k} ({self.s.maps[k]}; stages 0..{self.K - 1})"

    def _at(self, meta) -> dict:
        return dict(
            env_steps=meta["env_steps"],
            total_env_steps=meta["steps_before"] + meta["env_steps"],
            updates=meta["updates"],
            wall_time=self._clock(),
            time=time.time(),
        )

    def _write(self, row: dict, extra: dict | None = None) -> dict:
        """Log ``row`` plus the keys of ``extra`` (the trainer's numbers) that it does not have
        (a failed member's masked)."""
        for key, value in self._masked(extra or {}).items():
            row.setdefault(key, value)
        row = self._rlog.write(row)
        self._rows.append(row)
        self.progress(row.get("total_env_steps"), row)
        return row

    def _save(self, ckpts, ts, meta):
        self._rlog.sync()
        meta["metrics_bytes"] = self._rlog.tell()
        meta["wall_time"] = self._clock()
        self._stop.saving = True
        try:
            ckpts.save(meta["position"], ts, dict(meta))
            self._stop.unsaved = False
        finally:
            self._stop.saving = False

    def _export(self, ts, k):
        """Stage k's policy export (sfjax.policy): the parameters alone, no replay. Only a
        trainer's TrainState (params, memory, hp) has one; a test's fake state is skipped."""
        if not all(hasattr(ts, name) for name in ("params", "memory", "hp")):
            return
        from sfjax import policy

        path = policy.export_stage(self.dir, k, self.s, ts, self.env(k), self.tasks(k))
        log.info("stage %d's policy: %s", k, path)

    def _wandb_args(self) -> dict:
        s = self.s
        return dict(
            project=s.log.wandb_project,
            entity=s.log.wandb_entity,
            mode=s.log.wandb_mode,
            name=f"{s.task.name}/{s.method}/seed{s.run.seed}",
            config=report.read_config(self.dir),
        )

    def _media(self, ts, k, meta):
        """log.media: stage k's trajectory plot (and, with 'video', an mp4 of episode 0) of its
        policy export on the final test's starts (``sfjax.eval.evaluate``), in
        RUN_DIR/media/stage<k>_<map>, and to TensorBoard / W&B. A failure here is logged, not raised:
        the run goes on."""
        if self.s.log.media == "off" or not all(hasattr(ts, name) for name in ("params", "memory", "hp")):
            return
        from sfjax import eval as eval_lib, policy

        name = f"stage{k}_{self.s.maps[k]}"
        try:
            res = eval_lib.evaluate(
                policy.stage_dir(self.dir, k),
                task=k,
                env=self.env(k),
                video="mp4" if self.s.log.media == "video" else "none",
                out_dir=os.path.join(self.dir, "media", name),
            )
            files = res.data["media"]
            self._rlog.media(
                f"media/{name}", meta["steps_before"] + meta["env_steps"], files["plots"][0], files["video"], res.frames
            )
            log.info("stage %d's media: %s", k, res.out_dir)
        except Exception as e:  # a picture must not end a run
            log.warning("stage %d's media failed (%s: %s); training goes on", k, type(e).__name__, e)

    def _evaluate(self, stage, ts, k, meta):
        """The periodic tests of tasks 0..k, one after another; a row's ``seconds`` is its test's
        wall time."""
        for i in self.tasks(k):
            t0 = time.monotonic()
            ev = stage.evaluate(ts, self.key(1, k, meta["env_steps"], i), i)
            seconds = time.monotonic() - t0  # (host values: the test has run)
            row = dict(event="eval", stage=k, map=self.s.maps[k], task=i, task_map=self.s.maps[i])
            self._write(dict(**row, **self._at(meta), seconds=seconds), runlog.to_jsonable(dict(ev)))

    def _final_test(self, stage, ts, k, i, meta):
        """The Table 1 test of task i after stage k. An SF-RL old task (i < k with task slots) is
        also tested with the other test-time equation (Eq. 8 live heads / Eq. 9 preserved heads),
        as event 'final_test_other_eq' rows: the table uses agent.old_task_eq, the other shows
        whether the old task's solution survives in the preserved head. With run.final_test_eps,
        the test again at that ε (event 'final_test_eps')."""
        pre, tr = self.where(k)
        eqs = tuple(stage.old_task_eqs(i)) if isinstance(stage, OldTaskEqs) else ()  # the configured one first
        configured = {"old_task_eq": eqs[0]} if eqs else {}
        tests = [("final_test", ts, None, configured)]
        tests += [("final_test_other_eq", ts, eq, {"old_task_eq": eq}) for eq in eqs[1:]]
        eps = self.s.run.final_test_eps
        if eps is not None and isinstance(stage, TestEpsilon):
            tests.append(("final_test_eps", stage.with_test_eps(ts, eps), None, {**configured, "eps_eval": eps}))
        for event, ts_i, eq, extra in tests:
            out = stage.final_test(ts_i, i) if eq is None else stage.final_test(ts_i, i, eq=eq)
            for m, r in zip(self.members(), self.per_seed(out)):
                row = dict(event=event, stage=k, map=self.s.maps[k], task=i, **self._at(meta), test_map=self.s.maps[i])
                if self.s.members and any(x.hparams for x in self.s.members):  # a sweep: the member's label
                    extra = {**extra, "member": m.index, "hparams": dict(m.hparams)}
                status = {}
                if str(m.index) in meta["failed"]:  # its numbers are a NaN model's: masked
                    r, status = {key: None for key in r}, {"status": meta["failed"][str(m.index)]}
                row.update(pretrain_map=pre, transfer_map=tr, method=self.s.method, seed=m.seed, **extra, **status)
                self._write(row, r)

    def prefetch(self, compiler, k: int):
        """Stage k, made now, its programs (for ``abstract_state()``, the shapes its TrainState
        will have) and its A* test queued behind the current stage's compiles: the worker threads
        compile them while the current stage trains, so stage k starts without waiting for XLA."""
        stage = self.stage(k)
        run = self.s.run
        env = self.env(k)
        compiler.submit_call(k, "astar", lambda: astar_test(env, run.test_seed, run.final_test_episodes))
        if isinstance(stage, AbstractState):
            compiler.submit(stage, stage.abstract_state(), self.tasks(k), k)
        return stage

    def _astar(self, k, meta):
        run = self.s.run
        stats = astar_test(self.env(k), run.test_seed, run.final_test_episodes)
        row = dict(event="astar", stage=k, map=self.s.maps[k], **self._at(meta), test_map=self.s.maps[k])
        self._write(dict(**row, pretrain_map=None, transfer_map=None, method="astar", seed=run.seed), stats)
