"""Continuing a run directory (resume=true | auto | <path>), and stopping on SIGTERM / SIGINT with a
checkpoint so that the run can be continued."""

from __future__ import annotations

import os
import signal
import threading

from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from sfjax import runlog
from sfjax.cli.compose import CONFIG, TRAIN_KEYS, ConfigError, Setup, _plain, build, drop_retired, train_config

RESUME_FREE = ("resume", "shard", "log", "checkpoint", "hydra")  # may differ on resume: change nothing computed
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
STOPPED_RC = 3  # exit status of a run stopped by a signal after writing its checkpoint (resumable)


class Stopped(SystemExit):
    """SIGTERM / SIGINT arrived: the run saved a checkpoint at the end of its current chunk and
    stops (a SystemExit, so a -m sweep stops too instead of starting its next job)."""

    def __init__(self, msg: str):
        super().__init__(STOPPED_RC)
        self.msg = msg


class StopRequest:
    """While installed, the first SIGTERM / SIGINT sets ``signum`` (the loop checks it between
    chunks); a second one of the same kind acts as usual (kills the process)."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def install(self):
        if threading.current_thread() is threading.main_thread():  # signal.signal's rule
            for sig in STOP_SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        self.signum = signum
        signal.signal(signum, self._old.get(signum, signal.SIG_DFL))

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def check(self, run_dir: str, where: str) -> None:
        """Raise Stopped if a signal came (the caller has saved what there was to save)."""
        if self.signum is not None:
            raise Stopped(
                f"{signal.Signals(self.signum).name}: {run_dir} stopped {where} with its checkpoint "
                "written; continue it with resume=true (resume=auto in a -m sweep)"
            )


def has_run(run_dir: str) -> bool:
    """Whether ``run_dir`` holds a run's data (a config.yaml alone, from a run that failed before
    its first row, does not count)."""
    metrics = os.path.join(run_dir, runlog.METRICS)
    ckpts = os.path.join(run_dir, "checkpoints")
    return (os.path.exists(metrics) and os.path.getsize(metrics) > 0) or (
        os.path.isdir(ckpts) and bool(os.listdir(ckpts))
    )


def _explicit_train_overrides() -> list[str] | None:
    """The command line's overrides that change a run (None outside a Hydra app)."""
    if not HydraConfig.initialized():
        return None
    keys = [o.split("=", 1)[0].lstrip("+~") for o in HydraConfig.get().overrides.task]
    return [k for k in keys if k.split(".")[0] not in RESUME_FREE]


def _diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]} (run: {a!r}, now: {b!r})"]


def _saved_config(cfg, run_dir: str):
    """The config to continue a run with: the run's own config.yaml, which the command line must
    either leave alone (no training overrides) or repeat exactly."""
    path = os.path.join(run_dir, CONFIG)
    if not os.path.exists(path):
        return cfg
    saved = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    saved = drop_retired({k: saved.get(k) for k in TRAIN_KEYS})
    now = train_config(cfg)
    if saved.get("trainer") is None:
        saved["trainer"] = now["trainer"]
    if now != saved and _explicit_train_overrides() != []:
        diffs = _diff(saved, now)
        raise ConfigError(
            f"resume: the config differs from the run's {path}: {'; '.join(diffs[:8])}"
            + (f"; and {len(diffs) - 8} more" if len(diffs) > 8 else "")
            + ". Resume with no training overrides (the saved config is used) or with the run's own ones"
        )
    return {**{k: v for k, v in _plain(cfg).items() if k != "hydra"}, **saved}


def prepare(cfg, run_dir) -> tuple[Setup, dict, str, bool]:
    """(setup, the config to save or continue with, the run directory, whether it holds a run):
    decides between a new run and a continued one, and refuses what resume does not allow."""
    setup = build(cfg)
    if isinstance(setup.resume, str) and setup.resume != "auto":
        run_dir = os.path.abspath(os.path.expanduser(setup.resume))  # an existing directory (build checks)
    if run_dir is None and HydraConfig.initialized():
        run_dir = HydraConfig.get().runtime.output_dir
    if run_dir is None:
        raise ConfigError("run(): pass run_dir= (or call it inside the Hydra app)")
    run_dir = os.path.abspath(str(run_dir))
    os.makedirs(run_dir, exist_ok=True)
    existing = has_run(run_dir)
    if existing and setup.resume is False:
        raise ConfigError(
            f"{run_dir} already holds a run: pass resume=true to continue it, resume=auto (sweeps) to "
            "continue or start, or hydra.run.dir=<another dir> for a new run"
        )
    if not existing and (setup.resume is True or (isinstance(setup.resume, str) and setup.resume != "auto")):
        raise ConfigError(
            f"resume={setup.resume}: {run_dir} holds no run to continue (no {CONFIG} / {runlog.METRICS}); "
            "pass hydra.run.dir=<the run's directory> or resume=<path>, or resume=auto to start it"
        )
    if existing:
        cfg = _saved_config(cfg, run_dir)
        setup = build(cfg)
    return setup, train_config(cfg), run_dir, existing
