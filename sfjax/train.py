"""The Hydra entry point: ``python -m sfjax.train task=map3_to_map4 agent=sf_rl_transfer seed=3``.

Composes ``configs/`` (docs/TRAINING.md) on the schema of ``sfjax.agent.config``'s dataclasses,
checks every job's config before any JAX compile (``sfjax.cli.compose``), then trains the stages of
the task (``sfjax.cli.loop``, the trainer contract of docs/DESIGN.md), showing its progress here.

Programmatic use (tests, notebooks): ``run(compose([...]), make_stage=..., run_dir=...)``. A run
directory holds config.yaml (the resolved config), .hydra/, metrics.jsonl, tb/, checkpoints/,
results.json and curves_stage*.png.
"""

from __future__ import annotations

import logging
import os
import sys
import traceback
from typing import Callable, Sequence

from omegaconf import DictConfig, OmegaConf

from sfjax import report, runlog
from sfjax.cli.compose import CONFIG, CONFIG_DIR, ConfigError, check_overrides, import_trainer, integer_literals
from sfjax.cli.compile_ahead import use_compile_cache
from sfjax.cli.compose import Setup
from sfjax.cli.loop import LOSS_KEYS, Loop
from sfjax.cli.resume import prepare
from sfjax.cli.stop import Stopped, StopRequest, stopped_line

log = logging.getLogger("sfjax.train")


class Console:
    """``progress_fn`` of a run: the tqdm bar, a log line per test and per stage, the plots."""

    def __init__(self, setup: Setup, run_dir: str):
        self.s, self.dir, self.bar, self.step, self.finals, self.last_eval = setup, run_dir, None, 0, [], None

    def __call__(self, step, row: dict) -> None:
        s, event = self.s, row["event"]
        title = f"{s.task.name}  {s.method}  seed {s.run.seed}"
        if event == "start":
            self.bar = runlog.Progress(row["total"], initial=step, enabled=s.log.progress)
            self.step = step
        elif event == "train":
            k = row["stage"]
            # SF-RL Eq. 6 (Eq. 7 in omega stages), DQN, supervised
            losses = [key for key in LOSS_KEYS if isinstance(row.get(key), (int, float))]
            postfix = {losses[0]: row[losses[0]]} if losses else {}
            if self.last_eval is not None:
                postfix["test_reward"] = self.last_eval
            self.bar.update(step - self.step, desc=f"stage {k} {s.maps[k]}", **postfix)
            self.step = step
        elif event == "eval":
            reward = _mean(row.get("reward_mean"))
            if row["task"] == row["stage"]:
                self.last_eval = reward
            std = _fmt(_mean(row.get("reward_std")))
            where = f"stage {row['stage']} ({row['map']}) env step {row['env_steps']}"
            log.info("%s: test %s reward %s ± %s", where, row["task_map"], _fmt(reward), std)
        elif event == "final_test":
            score = f"{row.get('successes')}/{row.get('episodes')} reward {row.get('reward_mean')}"
            self.finals.append(f"{row['test_map']} {score}")
        elif event == "stage_end":
            k = row["stage"]
            log.info("stage %d (%s; stages 0..%d) done: %s", k, s.maps[k], len(s.maps) - 1, "; ".join(self.finals))
            self.finals, self.last_eval = [], None
            if s.log.plots and k < len(s.maps) - 1:  # the last stage's come with the results
                report.plot_run(self.dir, runlog.read_rows(os.path.join(self.dir, runlog.METRICS)), title=title)
        elif event == "end":
            self.bar.close()
            if s.log.plots:
                report.plot_run(self.dir, runlog.read_rows(os.path.join(self.dir, runlog.METRICS)), title=title)
            log.info("results: %s", row["results"])


def _mean(x):
    if isinstance(x, list):
        x = [v for v in x if v is not None]
        return sum(x) / len(x) if x else None
    return x


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def run(cfg, make_stage: Callable | None = None, run_dir: str | os.PathLike | None = None) -> list[dict]:
    """Train the task of ``cfg`` into ``run_dir`` (default: Hydra's output dir); returns the
    Table 1 rows written to results.json. ``make_stage``: the trainer's factory (default: the
    config's ``trainer`` import path)."""
    setup, saved, run_dir, existing = prepare(cfg, run_dir)
    use_compile_cache(setup.run.compile_cache, run_dir)
    make_stage = make_stage or import_trainer(setup.trainer)
    if not existing:
        saved.update(method=setup.method, maps=list(setup.maps))
        OmegaConf.save(OmegaConf.create(saved), os.path.join(run_dir, CONFIG))
    console = Console(setup, run_dir)
    try:
        return Loop(setup, make_stage, run_dir, progress_fn=console).run(resume=existing)
    finally:
        if console.bar is not None:
            console.bar.close()


def _fail(msg: str, rc: int = 2) -> None:
    print(f"sfjax.train: error: {msg}", file=sys.stderr)
    sys.exit(rc)


FAILED_JOBS_RC = 1  # a -m sweep in which some job failed (the others ran)
_FAILED: list[str] = []  # the failed jobs of this process's sweep


def _task_function(cfg: DictConfig):
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    try:  # what holds for every job of a sweep stops it at once
        if multirun and isinstance(cfg.resume, str) and cfg.resume != "auto":
            raise ConfigError(
                "resume=<path> continues one run; in a sweep use resume=auto (each job continues its own)"
            )
    except ConfigError as e:
        _fail(str(e))
    try:
        rows = run(cfg)
        if "optuna" in str(hc.sweeper.get("_target_", "")).lower():  # hydra/sweeper=lr_search: a number
            return objective(rows)
        return rows
    except ConfigError as e:
        if not multirun:
            _fail(str(e))
        _job_failed(hc, f"error: {e}")
    except Stopped as e:
        stopped_line(e)
        _requeue(hc, cfg)
        raise
    except Exception as e:
        from sfjax.checkpoints import WRITE_FAILED_RC, WriteFailed, disk_full

        if isinstance(e, WriteFailed) or disk_full(e):  # the sweep stops too: its disk is full
            _fail(str(e) if isinstance(e, WriteFailed) else f"no space left on device: {e}", WRITE_FAILED_RC)
        if not multirun:
            raise
        _job_failed(hc, f"{type(e).__name__}: {e}", traceback.format_exc())


def _job_failed(hc, what: str, trace: str | None = None) -> None:
    """A failed job of a -m sweep: one line, its traceback in its directory; the next jobs run."""
    out = hc.runtime.output_dir
    line = f"job {hc.job.num} ({out}) failed: {(what.splitlines() or [''])[0]}"
    if trace:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "traceback.txt"), "w", encoding="utf-8") as f:
            f.write(trace)
        line += f" (traceback: {os.path.join(out, 'traceback.txt')})"
    log.error("%s", line)
    _FAILED.append(out)


def objective(rows: list[dict]) -> float:
    """A run's number for a hyperparameter search (configs/hydra/sweeper/lr_search.yaml): the mean
    ``reward_mean`` of its last final tests (the last stage's on its own map, every member)."""
    last = [r for r in rows if r.get("method") != "astar"][-1]
    same = lambda r: all(r.get(k) == last.get(k) for k in ("test_map", "pretrain_map", "transfer_map"))
    vals = [r["reward_mean"] for r in rows if r.get("method") != "astar" and same(r)]
    return float(sum(vals) / len(vals))


def _requeue(hc, cfg) -> bool:
    """Under hydra/launcher=submitit_slurm (configs/hydra/launcher/): a run stopped by SIGTERM
    (preemption, or Slurm's --signal before the time limit) has written its checkpoint; queue the
    job again (``scontrol requeue``, as submitit does for its own signal) so that it goes on from it
    with resume=auto. Elsewhere, or past the launcher's max_num_timeout requeues, nothing."""
    import subprocess

    launcher = hc.launcher if "launcher" in hc else {}
    job = os.environ.get("SLURM_JOB_ID")
    if not str(launcher.get("_target_", "")).endswith("SlurmLauncher") or not job:
        return False
    if cfg.resume != "auto":
        log.warning("not requeued: the requeued job continues its run only with resume=auto")
        return False
    if int(os.environ.get("SLURM_RESTART_COUNT", 0)) >= int(launcher.get("max_num_timeout", 0)):
        log.warning("not requeued: hydra.launcher.max_num_timeout=%s requeues done", launcher.get("max_num_timeout"))
        return False
    if os.environ.get("SLURM_ARRAY_JOB_ID"):  # submitit submits job arrays
        job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ['SLURM_ARRAY_TASK_ID']}"
    log.warning("requeueing Slurm job %s (resume=auto continues it from its checkpoint)", job)
    return subprocess.run(["scontrol", "requeue", job], check=False).returncode == 0


_VALUE_FLAGS = ("--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd", "--cfg", "-c", "--package", "-p")
_NO_CHECK = ("-h", "--help", "--hydra-help", "--info", "-i", "--shell-completion", "-sc", "--version") + _VALUE_FLAGS[
    :6
]


def main(argv: Sequence[str] | None = None) -> None:
    """Check every job's overrides (one line and exit status 2 for a bad one), then Hydra's app;
    own configs (-cp / -cn / -cd) and help flags are left to Hydra."""
    import hydra

    argv = list(sys.argv[1:] if argv is None else argv)
    at = [i for i, a in enumerate(argv) if not a.startswith("-") and not (i and argv[i - 1] in _VALUE_FLAGS)]
    if not {a.split("=")[0] for a in argv} & set(_NO_CHECK):
        try:
            check_overrides([argv[i] for i in at], multirun=bool({"-m", "--multirun"} & set(argv)))
            for i, line in zip(at, integer_literals([argv[i] for i in at])):
                argv[i] = line
        except ConfigError as e:
            _fail(str(e))
    sys.argv = [sys.argv[0]] + argv
    stop = StopRequest(watch=True).install()  # from here a signal stops the process within seconds
    try:
        hydra.main(version_base=None, config_path=CONFIG_DIR, config_name="config")(_task_function)()
    finally:
        stop.restore()
    if _FAILED:
        print(f"sfjax.train: error: {len(_FAILED)} job(s) of the sweep failed: {', '.join(_FAILED)}", file=sys.stderr)
        sys.exit(FAILED_JOBS_RC)


if __name__ == "__main__":
    # Run the canonical module, not this __main__ copy: a trainer (or a test's fake one) that
    # imports sfjax.train then sees the functions the loop really calls.
    from sfjax.train import main as _main

    _main()
