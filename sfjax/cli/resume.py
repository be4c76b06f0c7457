"""Continuing a run directory (resume=true | auto | <path>); stopping on SIGTERM / SIGINT is
``sfjax.cli.stop``'s."""

from __future__ import annotations

import os

from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from sfjax import runlog
from sfjax.cli.compose import CONFIG, TRAIN_KEYS, ConfigError, Setup, _plain, build, drop_retired, train_config
from sfjax.cli.stop import STOP_SIGNALS, STOPPED_RC, Stopped, StopRequest  # noqa: F401 - their old home

# may differ on resume, change nothing computed: sections, and keys of a run section (a resume takes
# those from the command line, whatever the run saved: run.compile_cache, where programs are cached;
# run.final_test_eps, a second final test beside the first)
RESUME_FREE = ("resume", "shard", "log", "checkpoint", "hydra", "run.compile_cache", "run.final_test_eps")


def _resume_free(key: str) -> bool:
    return any(key == f or key.startswith(f + ".") for f in RESUME_FREE)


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
    return [k for k in keys if not _resume_free(k)]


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
    for section, key in (f.split(".", 1) for f in RESUME_FREE if "." in f):
        if key in (now.get(section) or {}):
            saved[section] = {**(saved.get(section) or {}), key: now[section][key]}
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
