"""The Hydra entry point: ``python -m sfjax.train task=map3_to_map4 agent=sf_rl_transfer seed=3``.

Composes ``configs/`` (see docs/TRAINING.md), turns it into the dataclasses of
``sfjax.agent.config``, checks everything (keys, values, env keys, maps) before any JAX compile,
then runs the stages of the task through the trainer contract (docs/DESIGN.md)::

    for k, map in enumerate(task.stages):
        stage = make_stage(agent, net, run, env_k, k, envs_before_k)
        ts = stage.init(key(seed, k), ts_of_stage_k-1)
        A* test of map k; a test on every task i <= k at env step 0
        while stage.env_steps(ts) < steps_of_stage(run, k):   # run.stage_steps[k], else run.steps_per_stage
            ts, m = stage.run_chunk(ts)            # a row of metrics.jsonl per chunk
            every run.eval_every steps: the tests of tasks 0..k
            every checkpoint.every_chunks chunks: an orbax checkpoint
        stage.final_test(ts, i) for i <= k;  a checkpoint
    results.json (Table 1 rows) and the learning-curve PNGs

Programmatic use (tests, notebooks): ``run(cfg, make_stage=..., run_dir=...)`` with a config from
``hydra.compose``. A run directory holds config.yaml (the resolved config), .hydra/,
metrics.jsonl, tb/, checkpoints/, results.json and curves_stage*.png.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from omegaconf import DictConfig, ListConfig, OmegaConf

from sfjax import report, runlog
from sfjax.agent import config as C

log = logging.getLogger("sfjax.train")

CONFIG_DIR = os.environ.get("SFJAX_CONFIG_DIR", str(Path(__file__).resolve().parent.parent / "configs"))
GROUPS = ("agent", "task", "env", "preset")
TOP_KEYS = ("seed", "resume", "shard", "trainer", "agent", "network", "run", "task", "env", "checkpoint", "log")
TRAIN_KEYS = ("seed", "agent", "network", "run", "task", "env", "trainer")  # a run's identity (checked on resume)
# Overrides that may differ when resuming (they do not change what is computed).
RESUME_FREE = ("resume", "shard", "log", "checkpoint", "hydra")
TASK_EXTRA = ("stage_env_overrides",)  # YAML task keys TaskConfig does not have: handled here
CONFIG = "config.yaml"
# Options removed from the config, each with the one behaviour kept: a run's saved config.yaml
# that still names one (resume, sfjax.pose) is read where it holds that value, refused otherwise.
RETIRED = {
    "agent": {"adam_impl": "optax"},
    "network": {"encoder_impl": None},
    "run": {"eval_tasks_together": False},
}


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
STOPPED_RC = 3  # exit status of a run stopped by a signal after writing its checkpoint (resumable)


class Stopped(SystemExit):
    """SIGTERM / SIGINT arrived: the run saved a checkpoint at the end of its current chunk and
    stops (a SystemExit, so a -m sweep stops too instead of starting its next job)."""

    def __init__(self, msg: str):
        super().__init__(STOPPED_RC)
        self.msg = msg


class _StopRequest:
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


class ConfigError(ValueError):
    """A bad config; its message names the key and the valid choices."""


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    every_chunks: int = 25  # a checkpoint every N chunks (and at every stage end)
    keep: int = 2  # the last N are kept


@dataclasses.dataclass(frozen=True)
class LogConfig:
    progress: bool = True
    tensorboard: bool = True
    plots: bool = True


@dataclasses.dataclass(frozen=True)
class Setup:
    """Everything a run needs, checked."""

    agent: C.AgentConfig
    net: C.NetworkConfig
    run: C.RunConfig
    task: C.TaskConfig
    checkpoint: CheckpointConfig
    log: LogConfig
    maps: tuple  # layout name of each stage (Table 1 rows)
    sources: tuple  # what make_env loads for each stage (a name or an absolute layout path)
    env_overrides: tuple  # the make_env overrides of each stage
    method: str
    trainer: str
    resume: Any  # False | True | "auto" | a path
    shard: tuple | None  # (i, n)


# ---- Hydra resolvers (used by configs/config.yaml's hydra: section and depth tasks) ------------


def _run_dir(resume, default):
    """hydra.run.dir: ``resume=/path`` continues that run in place."""
    if isinstance(resume, str) and resume not in ("auto", "true", "false"):
        return os.path.abspath(os.path.expanduser(resume))
    return default


def _suffix(override_dirname):
    return f",{override_dirname}" if override_dirname else ""


def _parse_shard(shard):
    if shard in (None, "", "null"):
        return None
    try:
        i, n = (int(x) for x in str(shard).split("/"))
    except ValueError:
        raise ConfigError(f"shard={shard!r}: expected 'i/n' with 0 <= i < n, e.g. shard=0/4") from None
    if not 0 <= i < n:
        raise ConfigError(f"shard={shard!r}: expected 'i/n' with 0 <= i < n, e.g. shard=0/4")
    return i, n


def _skipped(shard, job_num) -> bool:
    try:
        s = _parse_shard(shard)
    except ConfigError:
        return False  # the task function reports it
    return s is not None and int(job_num) % s[1] != s[0]


def _job_subdir(shard, job_num, default):
    """hydra.sweep.subdir: jobs of other shards get no directory of their own."""
    return "" if _skipped(shard, job_num) else default


def _output_subdir(output_dir, shard, job_num, mode):
    """hydra.output_subdir: no .hydra/ for jobs of other shards; never overwrite a run's .hydra/."""
    if "MULTIRUN" in str(mode) and _skipped(shard, job_num):
        return None
    if not os.path.exists(os.path.join(str(output_dir), ".hydra", "config.yaml")):
        return ".hydra"
    n = 1
    while os.path.exists(os.path.join(str(output_dir), ".hydra", f"resume-{n}")):
        n += 1
    return f".hydra/resume-{n}"


def _depth_lr(kind):
    """Depth tasks: 5e-5 for the RL agents (paper, Sec. V-B), the supervised learner keeps 2.5e-4."""
    return 2.5e-4 if kind == "supervised" else 5.0e-5


for _name, _fn in (
    ("sfjax_run_dir", _run_dir),
    ("sfjax_suffix", _suffix),
    ("sfjax_job_subdir", _job_subdir),
    ("sfjax_output_subdir", _output_subdir),
    ("sfjax_depth_lr", _depth_lr),
):
    OmegaConf.register_new_resolver(_name, _fn, replace=True)


# ---- config -> dataclasses ------------------------------------------------------------------


def _plain(node):
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _coerce(where: str, value, default, annotation=""):
    """``value`` as the type of the dataclass field whose default is ``default`` (and whose type
    annotation, a string under ``from __future__ import annotations``, tells a None default's)."""

    def bad(expected):
        return ConfigError(f"{where}={value!r}: expected {expected}")

    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool):
            raise bad("an integer")
        if isinstance(value, float) and value.is_integer():
            return int(value)  # 1e4 on the command line
        if not isinstance(value, int):
            raise bad("an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise bad(f"a list like {list(default)}")
        return tuple(_coerce(f"{where}[{i}]", v, default[0]) if default else v for i, v in enumerate(value))
    if default is None and "Tuple[int" in str(annotation):  # Optional[Tuple[int, ...]]
        if value is None:
            return None
        if not isinstance(value, (list, tuple)):
            raise bad("a list of integers like [150000, 600000], or null")
        return tuple(_coerce(f"{where}[{i}]", v, 0) for i, v in enumerate(value))
    if default is None and "tuple" in str(annotation) and isinstance(value, (list, tuple)):  # Union[None, str, tuple]
        return tuple(_coerce(f"{where}[{i}]", v, "", str) for i, v in enumerate(value))
    if default is None and "str" in str(annotation):  # Optional[str]
        if value is not None and not isinstance(value, str):
            raise bad("a string or null")
        return value
    if default is None:  # Optional[dict]
        if value is not None and not isinstance(value, dict):
            raise bad("a mapping or null")
        return value
    return value


def _section(cls, name: str, node, extra: Sequence[str] = ()) -> tuple[Any, dict]:
    """(``cls`` built from config section ``name``, the ``extra`` keys found there)."""
    d = _plain(node)
    if d is None:
        d = {}
    if not isinstance(d, dict):
        raise ConfigError(f"{name}: expected a mapping of {cls.__name__} fields, got {d!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    d = _drop_retired(name, d)
    for key in d:
        if key not in fields and key not in extra:
            raise ConfigError(
                f"unknown key {name}.{key}; valid keys of {name}: {', '.join(list(fields) + list(extra))}"
            )
    kwargs = {k: _coerce(f"{name}.{k}", v, fields[k].default, fields[k].type) for k, v in d.items() if k in fields}
    return cls(**kwargs), {k: d[k] for k in extra if k in d}


def _drop_retired(name: str, d):
    """Section ``name`` without the ``RETIRED`` keys that hold the behaviour kept; ConfigError for
    one that asks for another."""
    retired = RETIRED.get(name, {})
    if not isinstance(d, dict) or not retired.keys() & d.keys():
        return d
    for key in retired.keys() & d.keys():
        if d[key] != retired[key]:
            raise ConfigError(
                f"{name}.{key}={d[key]!r}: this option was removed; a config may name it only with "
                f"{retired[key]!r}, the behaviour that was kept"
            )
    return {k: v for k, v in d.items() if k not in retired}


def _env_keys() -> list[str]:
    from sfjax.mazes.env import config_keys

    return config_keys()


def _env_dict(where: str, d) -> dict:
    """A make_env override mapping, its keys checked against ``config_keys()``."""
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping of make_env overrides, got {d!r}")
    keys = _env_keys()
    out = {}
    for k, v in d.items():
        if str(k).split(".")[-1] not in keys:
            raise ConfigError(
                f"unknown env key {where}.{k}; valid keys (sfjax.mazes.env.config_keys()): {', '.join(keys)}"
            )
        out[k] = tuple(v) if isinstance(v, list) else v
    return out


def _import(path: str) -> Callable:
    mod, _, attr = path.partition(":") if ":" in path else path.rpartition(".")
    try:
        return getattr(importlib.import_module(mod), attr)
    except ModuleNotFoundError as e:
        if e.name and mod.startswith(e.name):
            raise ConfigError(
                f"trainer={path!r}: module {mod!r} not found"
                + (" (sfjax.agent.trainer is not written yet?)" if "sfjax.agent.trainer" in mod else "")
            ) from None
        raise
    except AttributeError:
        raise ConfigError(f"trainer={path!r}: {mod} has no {attr!r}") from None


def build(cfg) -> Setup:
    """The composed config as checked dataclasses; raises ConfigError with the valid choices."""
    if isinstance(cfg, dict):
        cfg = OmegaConf.create(cfg)
    for key in cfg:
        if key not in TOP_KEYS and key != "hydra":
            raise ConfigError(
                f"unknown key {key!r}; valid top-level keys: {', '.join(TOP_KEYS)} (config groups: {', '.join(GROUPS)})"
            )
    try:
        agent, _ = _section(C.AgentConfig, "agent", cfg.get("agent"))
        net, _ = _section(C.NetworkConfig, "network", cfg.get("network"))
        run_node = _plain(cfg.get("run")) or {}
        seed = _coerce("seed", _plain(cfg.get("seed", 0)), 0)
        if isinstance(run_node, dict):
            if run_node.get("seed", seed) != seed:
                raise ConfigError(
                    f"run.seed={run_node['seed']} differs from seed={seed}: set the seed with seed=N "
                    "(run.seed follows it)"
                )
            run_node = {**run_node, "seed": seed}
        run, _ = _section(C.RunConfig, "run", run_node)
        task, extra = _section(C.TaskConfig, "task", cfg.get("task"), extra=TASK_EXTRA)
        ckpt, _ = _section(CheckpointConfig, "checkpoint", cfg.get("checkpoint"))
        logc, _ = _section(LogConfig, "log", cfg.get("log"))
    except Exception as e:  # OmegaConf interpolation errors and the like
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{type(e).__name__}: {e}") from None
    if not task.stages:
        raise ConfigError(
            f"task {task.name!r} has no stages; task.stages is a list of maps ({', '.join(_maps())}) or layout files"
        )
    try:
        C.validate(agent, net, run, task)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if agent.max_tasks > len(task.stages):
        # Slots beyond the task's stages would stay empty but still cost a replay slot (GBs per
        # seed at 64x64) and ψ heads in every update: use exactly one slot per stage.
        agent = dataclasses.replace(agent, max_tasks=len(task.stages))
    counts = [(f"run.{key}", getattr(run, key)) for key in ("eval_every", "steps_per_stage")]
    counts += [(f"run.stage_steps[{i}]", n) for i, n in enumerate(run.stage_steps or ())]
    for where, n in counts:
        if n % run.chunk_steps:
            raise ConfigError(
                f"{where}={n} must be a multiple of run.chunk_steps={run.chunk_steps} "
                "(the loop tests and stops between chunks)"
            )
    for key in ("eval_steps", "eval_envs", "final_test_episodes"):
        if getattr(run, key) < 1:
            raise ConfigError(f"run.{key} must be >= 1, got {getattr(run, key)}")
    if run.test_seed in range(run.seed, run.seed + run.num_seeds):
        raise ConfigError(
            f"seed={run.seed} (with run.num_seeds={run.num_seeds}) includes run.test_seed={run.test_seed}: "
            "the final test's seed is never used in training; choose another seed or run.test_seed"
        )
    for key in ("every_chunks", "keep"):
        if getattr(ckpt, key) < 1:
            raise ConfigError(f"checkpoint.{key} must be >= 1, got {getattr(ckpt, key)}")

    # env overrides: task-wide, per stage, then the env group / command line (null = not set)
    base = _env_dict("task.env_overrides", task.env_overrides)
    per_stage = extra.get("stage_env_overrides")
    if per_stage is not None and (not isinstance(per_stage, list) or len(per_stage) != len(task.stages)):
        raise ConfigError(
            f"task.stage_env_overrides must be a list of {len(task.stages)} mappings (or nulls), "
            f"one per stage of {list(task.stages)}; got {per_stage!r}"
        )
    env_node = _plain(cfg.get("env")) or {}
    top = _env_dict(
        "env", {k: v for k, v in env_node.items() if v is not None} if isinstance(env_node, dict) else env_node
    )
    from sfjax.mazes import env as env_lib, layout as layout_lib

    maps, sources, overrides, shapes = [], [], [], []
    for k, s in enumerate(task.stages):
        if not isinstance(s, str):
            raise ConfigError(f"task.stages[{k}]={s!r}: expected a map name ({', '.join(_maps())}) or a layout file")
        try:
            lay = layout_lib.load(s)
        except (OSError, ValueError) as e:
            raise ConfigError(f"task.stages[{k}]: {e}") from None
        ov = {**base, **_env_dict(f"task.stage_env_overrides[{k}]", per_stage[k] if per_stage else None), **top}
        try:
            ec = env_lib.make_config(lay, **ov)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"stage {k} ({lay.name}): {e}") from None
        maps.append(lay.name)
        sources.append(s if s.lower() in layout_lib.registered() else os.path.abspath(s))
        overrides.append(ov)
        shapes.append((ec.image_size, ec.obs, ec.frame_stack))
    if len(set(shapes)) > 1:
        raise ConfigError(
            "the stages of a task share one network, so one observation: (image_size, obs, frame_stack) = "
            + ", ".join(f"{m}: {s}" for m, s in zip(maps, shapes))
        )
    n_up = len(net.decoder_features) + 1
    if agent.kind == "sf_rl" and shapes[0][0] % 2**n_up:
        raise ConfigError(
            f"image_size={shapes[0][0]} is not divisible by 2^{n_up}: the decoder has {n_up} "
            f"up-sampling layers (network.decoder_features={list(net.decoder_features)}); use fewer widths "
            "or another image size"
        )

    resume = _plain(cfg.get("resume", False))
    if resume is None:
        resume = False
    if not isinstance(resume, (bool, str)):
        raise ConfigError(f"resume={resume!r}: expected false, true, auto or the path of a run directory")
    shard = _parse_shard(_plain(cfg.get("shard")))
    trainer = _plain(cfg.get("trainer")) or "sfjax.agent.trainer:make_stage"
    if not isinstance(trainer, str):
        raise ConfigError(f"trainer={trainer!r}: expected an import path like 'package.module:make_stage'")
    return Setup(
        agent=agent,
        net=net,
        run=run,
        task=task,
        checkpoint=ckpt,
        log=logc,
        maps=tuple(maps),
        sources=tuple(sources),
        env_overrides=tuple(overrides),
        method=report.method_name(agent.kind, agent.transfer),
        trainer=trainer,
        resume=resume,
        shard=shard,
    )


def _maps() -> list[str]:
    from sfjax.mazes.layout import registered

    return registered()


def group_options(group: str) -> list[str]:
    d = os.path.join(CONFIG_DIR, group)
    return sorted(f[:-5] for f in os.listdir(d) if f.endswith(".yaml")) if os.path.isdir(d) else []


def train_config(cfg) -> dict:
    """The resolved sections that define a run (written to <run dir>/config.yaml)."""
    if isinstance(cfg, dict):
        cfg = OmegaConf.create(cfg)
    return {k: _plain(cfg.get(k)) for k in TRAIN_KEYS}


# ---- command-line checks (before Hydra composes) --------------------------------------------

_VALUE_FLAGS = {
    "--config-path",
    "-cp",
    "--config-name",
    "-cn",
    "--config-dir",
    "-cd",
    "--cfg",
    "-c",
    "--package",
    "-p",
    "--experimental-rerun",
}
_PASS_FLAGS = {
    "-h",
    "--help",
    "--hydra-help",
    "--info",
    "-i",
    "--shell-completion",
    "-sc",
    "--version",
    "--config-path",
    "-cp",
    "--config-name",
    "-cn",
    "--config-dir",
    "-cd",
}  # own configs: Hydra checks


def split_argv(argv: Sequence[str]) -> tuple[list[str], bool, bool]:
    """(overrides, multirun, whether to skip the checks: --help and friends)."""
    overrides, multirun, skip, i = [], False, False, 0
    while i < len(argv):
        a = argv[i]
        if a in ("-m", "--multirun"):
            multirun = True
        elif a.startswith("-"):
            if a in _VALUE_FLAGS:
                i += 1
            if a.split("=")[0] in _PASS_FLAGS:
                skip = True
        else:
            overrides.append(a)
        i += 1
    return overrides, multirun, skip


def _section_keys() -> dict:
    return {
        "agent": [f.name for f in dataclasses.fields(C.AgentConfig)],
        "network": [f.name for f in dataclasses.fields(C.NetworkConfig)],
        "run": [f.name for f in dataclasses.fields(C.RunConfig)],
        "task": [f.name for f in dataclasses.fields(C.TaskConfig)] + list(TASK_EXTRA),
        "checkpoint": [f.name for f in dataclasses.fields(CheckpointConfig)],
        "log": [f.name for f in dataclasses.fields(LogConfig)],
        "env": _env_keys(),
    }


def check_overrides(overrides: Sequence[str], multirun: bool = False) -> None:
    """Refuse bad command-line overrides with the valid choices; with ``multirun`` compose and
    check every job of the sweep, so that job 7 cannot fail after jobs 0-6 trained for hours."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as e:
        raise ConfigError(" ".join(str(e).split())) from None
    sections = _section_keys()
    for o in parsed:
        key = o.key_or_group
        head, _, rest = key.partition(".")
        if head.split("/")[0] == "hydra":  # hydra.run.dir=..., hydra/launcher=...: Hydra's own
            continue
        if o.is_sweep_override() and not multirun:
            raise ConfigError(f"{o.input_line!r} is a sweep: add -m (multirun) to run one job per value")
        if head in GROUPS and not rest:
            valid = group_options(head)
            values = list(o.sweep_string_iterator()) if o.is_sweep_override() else [o.get_value_element_as_str()]
            for v in values:
                if v not in valid and not (head == "preset" and str(v) in ("null", "None")):
                    raise ConfigError(
                        f"unknown {head} {v!r}; valid {head}s: {', '.join(valid)}"
                        + (
                            ""
                            if head != "task"
                            else " (or make a task file in configs/task/ listing maps or layout files)"
                        )
                    )
            continue
        if head not in TOP_KEYS:
            raise ConfigError(
                f"unknown key {key!r}; valid top-level keys: {', '.join(TOP_KEYS)} (config groups: {', '.join(GROUPS)})"
            )
        if rest and head in sections:
            sub = rest.split(".")
            if head == "task" and sub[0] in ("env_overrides", "stage_env_overrides"):
                if sub[0] == "env_overrides" and len(sub) > 1 and sub[-1] not in sections["env"]:
                    raise ConfigError(
                        f"unknown env key {key!r}; valid keys (sfjax.mazes.env.config_keys()): "
                        f"{', '.join(sections['env'])}"
                    )
                continue
            if sub[0] not in sections[head]:
                what = "env key" if head == "env" else "key"
                raise ConfigError(f"unknown {what} {key!r}; valid keys of {head}: {', '.join(sections[head])}")
        elif rest and head not in sections:
            raise ConfigError(f"{key!r}: {head} is a value, not a section")
    jobs = [list(overrides)]
    if multirun:
        try:
            from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

            batches = BasicSweeper.split_arguments([o for o in parsed if not o.key_or_group.startswith("hydra")], None)
            jobs = [list(j) for b in batches for j in b]
        except Exception:  # glob() sweeps and other things Hydra expands itself: compose checks them
            jobs = []
    for job in jobs:
        cfg = compose([j for j in job if not j.lstrip("+~").startswith("hydra")])
        build(cfg)


def compose(overrides: Sequence[str] = ()) -> DictConfig:
    """``configs/config.yaml`` with ``overrides`` (Hydra's Compose API), errors as ConfigError."""
    from hydra import compose as hydra_compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None, job_name="train"):
            return hydra_compose(config_name="config", overrides=list(overrides))
    except (HydraException, OmegaConfBaseException) as e:
        msg = str(e)
        if e.__cause__ is not None and str(e.__cause__) not in msg:
            msg += " " + str(e.__cause__)
        raise ConfigError(" ".join(msg.split())) from None


# ---- the run --------------------------------------------------------------------------------


def _has_run(run_dir: str) -> bool:
    """Whether ``run_dir`` holds a run's data (a config.yaml alone, from a run that failed before
    its first row, does not count)."""
    metrics = os.path.join(run_dir, runlog.METRICS)
    ckpts = os.path.join(run_dir, "checkpoints")
    return (os.path.exists(metrics) and os.path.getsize(metrics) > 0) or (
        os.path.isdir(ckpts) and bool(os.listdir(ckpts))
    )


def _hydra_output_dir() -> str | None:
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get().runtime.output_dir if HydraConfig.initialized() else None


def _explicit_train_overrides() -> list[str] | None:
    """The command line's overrides that change a run (None outside a Hydra app)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    out = []
    for o in HydraConfig.get().overrides.task:
        key = o.split("=", 1)[0].lstrip("+~")
        if key.split(".")[0] not in RESUME_FREE:
            out.append(o)
    return out


def _diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += _diff(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]} (run: {a!r}, now: {b!r})"]


def _resume_setup(cfg, run_dir: str) -> DictConfig:
    """The config to continue a run with: the run's own config.yaml, which the command line must
    either leave alone (no training overrides) or repeat exactly."""
    path = os.path.join(run_dir, CONFIG)
    if not os.path.exists(path):
        return cfg
    saved = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    saved = {k: _drop_retired(k, saved.get(k)) for k in TRAIN_KEYS}
    now = train_config(cfg)
    if saved.get("trainer") is None:
        saved["trainer"] = now["trainer"]
    explicit = _explicit_train_overrides()
    if now != saved and explicit != []:
        diffs = _diff(saved, now)
        raise ConfigError(
            f"resume: the config differs from the run's {path}: {'; '.join(diffs[:8])}"
            + (f"; and {len(diffs) - 8} more" if len(diffs) > 8 else "")
            + ". Resume with no training overrides (the saved config is used) or with the run's own ones"
        )
    merged = OmegaConf.create({k: v for k, v in _plain(cfg).items() if k != "hydra"})
    for k in TRAIN_KEYS:
        merged[k] = saved[k]
    return merged


def run(cfg, make_stage: Callable | None = None, run_dir: str | os.PathLike | None = None) -> list[dict]:
    """Train the task of ``cfg`` into ``run_dir`` (default: Hydra's output dir); returns the
    Table 1 rows written to results.json. ``make_stage``: the trainer's factory (default: the
    config's ``trainer`` import path)."""
    setup = build(cfg)
    if isinstance(setup.resume, str) and setup.resume != "auto":
        run_dir = os.path.abspath(os.path.expanduser(setup.resume))
        if not os.path.isdir(run_dir):
            raise ConfigError(f"resume={setup.resume!r}: no such run directory")
    run_dir = run_dir if run_dir is not None else _hydra_output_dir()
    if run_dir is None:
        raise ConfigError("run(): pass run_dir= (or call it inside the Hydra app)")
    run_dir = os.path.abspath(str(run_dir))
    os.makedirs(run_dir, exist_ok=True)
    existing = _has_run(run_dir)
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
        cfg = _resume_setup(cfg, run_dir)
        setup = build(cfg)
    if make_stage is None:
        make_stage = _import(setup.trainer)
    if not existing:
        saved = train_config(cfg)
        saved["method"] = setup.method
        saved["maps"] = list(setup.maps)
        OmegaConf.save(OmegaConf.create(saved), os.path.join(run_dir, CONFIG))
    return _Loop(setup, make_stage, run_dir).run(resume=existing)


def device_memory_limit() -> int | None:
    """Bytes the first device's allocator may use (XLA_PYTHON_CLIENT_MEM_FRACTION applied), or None
    where the backend does not say (CPU)."""
    import jax

    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # backends without memory stats
        return None
    limit = stats.get("bytes_limit")
    return int(limit) if limit else None


def check_state_memory(stage, k: int, setup) -> None:
    """Log the size of stage k's TrainState (all seeds) and refuse, before any compile, one that
    cannot fit the device: the replay and next-frame rings are most of it (num_seeds x task slots
    x replay_capacity frames each)."""
    abstract = getattr(stage, "abstract_state", None)
    if not callable(abstract):
        return
    import jax
    import numpy as np

    try:
        tree = abstract()
    except Exception as e:  # a stage that cannot describe its state: nothing to check
        log.debug("stage %d: no abstract state (%s)", k, e)
        return
    size = lambda t: sum(
        int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize
        for x in jax.tree_util.tree_leaves(t)
        if hasattr(x, "shape") and hasattr(x, "dtype")
    )
    total = size(tree)
    frames = size([getattr(tree, "replay", None), getattr(tree, "next_frames", None)])
    limit = device_memory_limit()
    gb = lambda b: f"{b / 1e9:.3g} GB"
    log.info(
        "stage %d: TrainState %s for %d seed(s), of which replay and next frames %s%s",
        k,
        gb(total),
        setup.run.num_seeds,
        gb(frames),
        f"; the device allows {gb(limit)}" if limit else "",
    )
    if limit and total > limit:
        raise ConfigError(
            f"stage {k} ({setup.maps[k]}): the TrainState needs {gb(total)} "
            f"({gb(frames)} of replay and next frames) but the device allows {gb(limit)}; "
            f"lower run.num_seeds={setup.run.num_seeds} or agent.replay_capacity={setup.agent.replay_capacity}, "
            f"store depth as agent.replay_float_dtype=float16 (now {setup.agent.replay_float_dtype}), "
            "or raise XLA_PYTHON_CLIENT_MEM_FRACTION"
        )


class _BackgroundCompiler:
    """Compiles a stage's programs (``Stage.compile_jobs``: its periodic tests, its chunk, its
    final tests) in worker threads from the stage's start (run.background_compile), while the
    main thread compiles and runs the A* test, the first periodic tests and the chunks. XLA
    compiles on the host, one program per thread, so the stage start waits for the longest
    compile instead of their sum, and the final tests' compiles hide behind the training. The
    next stage's jobs and A* test are queued behind them (``_Loop._prefetch``), so they are done
    while this stage trains. Before the loop runs a part it waits for that part's jobs of that
    stage (``wait``), so no program is compiled twice.
    A failed job only costs the compile it was meant to save: it is logged and the program
    compiles inline. On the GPU a background compile autotunes its kernels while the first tests
    run: brief, small kernels beside it."""

    WORKERS = 3  # one program each of eval, chunk, final at a time; at most cpu_count - 1

    def __init__(self, enabled: bool):
        self.enabled, self.pool, self.futures = enabled, None, {}  # futures: {stage k: {part: [future]}}
        self.queued: set = set()  # stages whose compile jobs are queued

    def _pool(self):
        if self.pool is None:
            import concurrent.futures

            workers = max(1, min(self.WORKERS, (os.cpu_count() or 2) - 1))
            self.pool = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="sfjax-compile")
        return self.pool

    def submit(self, stage, ts, tasks, k: int = 0) -> None:
        """Queue stage k's compile jobs for states shaped like ``ts`` (or its ``abstract_state()``),
        unless they are queued already (a stage prefetched while the one before it trained)."""
        fn = getattr(stage, "compile_jobs", None)
        if not (self.enabled and callable(fn)) or k in self.queued:
            return
        from sfjax.agent.trainer import shapes_of

        self.queued.add(k)
        jobs = fn(shapes_of(ts), tasks)  # shapes taken now: run_chunk donates ts
        pool, mine = self._pool(), self.futures.setdefault(k, {})
        for part, part_jobs in jobs.items():
            mine.setdefault(part, []).extend(pool.submit(job) for job in part_jobs)

    def submit_call(self, k: int, part: str, fn) -> None:
        """Queue one more job for stage k (e.g. its A* test), waited for like a compile."""
        if self.enabled:
            self.futures.setdefault(k, {}).setdefault(part, []).append(self._pool().submit(fn))

    def wait(self, k: int, part: str | None = None, cancel_pending: bool = False) -> None:
        """Block until stage k's ``part`` programs (None: every part's) are compiled (a no-op once
        waited for, or if none). ``cancel_pending``: a job still queued is dropped instead (the
        caller does the work itself rather than wait behind other jobs)."""
        parts = self.futures.get(k, {})
        for p in list(parts) if part is None else [part]:
            for future in parts.pop(p, []):
                if cancel_pending and future.cancel():
                    continue
                try:
                    future.result()
                except Exception as e:  # noqa: BLE001 - the program compiles inline instead
                    log.warning(
                        "stage %d: background compile of a %s program failed (%s: %s); compiling it inline",
                        k,
                        p,
                        type(e).__name__,
                        e,
                    )

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None


class _Loop:
    """The stage / chunk loop of one run, with its log, checkpoints and results."""

    def __init__(self, setup: Setup, make_stage: Callable, run_dir: str):
        self.s, self.make_stage, self.dir = setup, make_stage, run_dir
        self.K = len(setup.maps)
        self._envs: dict = {}

    # -- pieces
    def env(self, k: int):
        if k not in self._envs:
            self._envs[k] = make_env(self.s.sources[k], self.s.env_overrides[k])
        return self._envs[k]

    def stage(self, k: int):
        s = self.s
        stage = self.make_stage(s.agent, s.net, s.run, self.env(k), k, [self.env(i) for i in range(k)])
        check_state_memory(stage, k, s)
        return stage

    def key(self, *path: int):
        """The key of ``path`` (0, k: stage k's init; 1, k, env_steps, task: a periodic test).

        With ``run.num_seeds = S > 1`` it is [S] keys, one per vmapped seed, and seed i's is the
        key a ``seed=run.seed+i run.num_seeds=1`` run makes: a seed's label in ``results.json``
        names one run, whichever sweep it was vmapped in (seed=0 with 3 seeds and seed=1 with 3
        share seeds 1 and 2; seed 4 of seed=3 with 3 is ``seed=4`` alone, up to vmap's rounding).
        Runs before 2026-12-24 split one key into the seeds', so their labels did
        not: a seed's run there is reproduced by its sweep's own command at its commit. The
        supervised learner's labelled set is one for all vmapped seeds (made from run.seed).
        """
        import jax
        import jax.numpy as jnp

        def one(seed):
            key = jax.random.PRNGKey(seed)
            for p in path:
                key = jax.random.fold_in(key, p)
            return key

        if self.s.run.num_seeds == 1:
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
        return [self.s.run.seed + i for i in range(self.s.run.num_seeds)]

    def per_seed(self, row) -> list[dict]:
        """A final_test result as one dict per vmapped seed."""
        if isinstance(row, (list, tuple)):
            return [runlog.to_jsonable(r) for r in row]
        row = runlog.to_jsonable(dict(row))
        n = self.s.run.num_seeds
        if n == 1:
            return [{k: (v[0] if isinstance(v, list) and len(v) == 1 else v) for k, v in row.items()}]
        return [{k: (v[i] if isinstance(v, list) else v) for k, v in row.items()} for i in range(n)]

    def template(self, stage, k: int, how: str):
        """A TrainState of stage k's structure to restore into: the Stage's ``abstract_state()``
        if it has one, else ``init(key, None)``, else (a transfer stage that needs ``prev``) the
        states of stages 0..k built in turn."""
        if how == "abstract":
            return stage.abstract_state()
        if how == "init":
            return stage.init(self.key(0, k), None)
        prev = None
        for j in range(k + 1):
            prev = (stage if j == k else self.stage(j)).init(self.key(0, j), prev)
        return prev

    # -- the loop
    def run(self, resume: bool) -> list[dict]:
        from sfjax.checkpoints import Checkpoints

        s, K, run = self.s, self.K, self.s.run
        metrics = os.path.join(self.dir, runlog.METRICS)
        ckpts = Checkpoints(os.path.join(self.dir, "checkpoints"), keep=s.checkpoint.keep)
        pos = ckpts.latest() if resume else None
        meta = dict(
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
        )
        k, ts, prev, stage = 0, None, None, None
        if resume:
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
            if os.path.exists(metrics):
                orphan = runlog.truncate(metrics, meta["metrics_bytes"])
                if orphan:
                    log.info("resume: rows after the checkpoint moved to %s (they are written again)", orphan)
            if pos is not None and meta["finished"]:
                k = K  # nothing to train: rewrite the results and plots
            elif pos is not None:
                k = meta["stage"]
                stage = self.stage(k)
                ts = self._restore(ckpts, pos, stage, k)
                if meta["stage_done"]:
                    prev, ts, stage, k = ts, None, None, k + 1
            else:
                log.info("resume: %s has no checkpoint yet; starting from the beginning", self.dir)
        rows = runlog.read_rows(metrics)
        clock = runlog.Clock(meta["wall_time"])
        total_done = meta["steps_before"] + meta["env_steps"]
        rlog = runlog.RunLog(
            self.dir, tensorboard=s.log.tensorboard, purge_step=total_done + 1 if pos is not None else None
        )
        bar = runlog.Progress(
            sum(C.steps_of_stage(run, i) for i in range(K)), initial=total_done, enabled=s.log.progress
        )
        self._rows, self._rlog, self._clock = rows, rlog, clock
        stop = _StopRequest()
        compiler = _BackgroundCompiler(run.background_compile)
        prefetched: dict = {}  # stage k -> its Stage, made and queued for compiling while k - 1 trains
        try:
            stop.install()
            while k < K:
                self._check_stop(stop, k, None)
                if stage is None:
                    stage = prefetched.pop(k, None) or self.stage(k)
                new_stage = ts is None  # else a stage restored from a checkpoint
                if new_stage:
                    ts = stage.init(self.key(0, k), prev)
                    prev = None
                    meta.update(stage=k, chunk=0, stage_done=False, env_steps=0, updates=0, next_eval=run.eval_every)
                compiler.submit(stage, ts, self.tasks(k), k)
                if compiler.enabled and k + 1 < K and k + 1 not in prefetched:
                    prefetched[k + 1] = self._prefetch(compiler, k + 1)
                if new_stage:
                    compiler.wait(k, "astar", cancel_pending=True)  # prefetched, or computed here
                    self._astar(k, meta)
                    compiler.wait(k, "eval")
                    self._evaluate(stage, ts, k, meta)
                steps = int(stage.env_steps(ts))
                compiler.wait(k, "chunk")
                n_k = C.steps_of_stage(run, k)  # this stage's env steps (run.stage_steps)
                while steps < n_k:
                    t0 = time.monotonic()
                    ts, m = stage.run_chunk(ts)
                    m = runlog.to_jsonable(dict(m))
                    new = int(stage.env_steps(ts))
                    dt = time.monotonic() - t0
                    meta["chunk"] += 1
                    meta["position"] += 1
                    meta["env_steps"] = new
                    if "updates" in m:
                        meta["updates"] = m.pop("updates")
                    self._write(
                        dict(
                            event="train",
                            stage=k,
                            map=s.maps[k],
                            chunk=meta["chunk"],
                            **self._at(meta),
                            steps_per_sec=(new - steps) / dt if dt > 0 else None,
                        ),
                        m,
                    )
                    bar.update(new - steps, desc=f"{k + 1}/{K} {s.maps[k]}", **_postfix(m, self._last_eval(k)))
                    steps = new
                    if steps >= meta["next_eval"]:
                        compiler.wait(k, "eval")
                        self._evaluate(stage, ts, k, meta)
                        meta["next_eval"] = (steps // run.eval_every + 1) * run.eval_every
                    if steps < n_k:  # (the stage's end has its own checkpoint)
                        if meta["chunk"] % s.checkpoint.every_chunks == 0 or stop.signum is not None:
                            self._save(ckpts, ts, meta)
                        self._check_stop(stop, k, steps)
                compiler.wait(k)  # the final tests' (and any part a restored stage did not run)
                for i in self.tasks(k):
                    self._final_test(stage, ts, k, i, meta)
                meta["position"] += 1
                meta["stage_done"] = True
                meta["finished"] = k == K - 1
                self._save(ckpts, ts, meta)
                summary = "; ".join(
                    f"{r['test_map']} {r.get('successes')}/{r.get('episodes')} reward {r.get('reward_mean')}"
                    for r in self._rows
                    if r.get("event") == "final_test" and r.get("stage") == k
                )
                log.info("stage %d/%d (%s) done: %s", k + 1, K, s.maps[k], summary)
                if s.log.plots and k < K - 1:  # the last stage's come with the results
                    report.plot_run(self.dir, self._rows, title=self._title())
                meta["steps_before"] += steps
                meta["env_steps"] = 0
                prev, ts, stage, k = ts, None, None, k + 1
        finally:
            compiler.close()
            stop.restore()
            bar.close()
            rlog.close()
            ckpts.close()
        path = report.write_results(self.dir, self._rows)
        if s.log.plots:
            report.plot_run(self.dir, self._rows, title=self._title())
        log.info("results: %s", path)
        return report.results(self._rows)

    def _check_stop(self, stop, k: int, steps):
        """Raise Stopped if a stop signal came (the caller has saved what there was to save)."""
        if stop.signum is None:
            return
        where = (
            f"stage {k + 1}/{self.K} ({self.s.maps[k]}) at env step {steps}"
            if steps is not None
            else f"before stage {k + 1}/{self.K} ({self.s.maps[k]})"
        )
        raise Stopped(
            f"{signal.Signals(stop.signum).name}: {self.dir} stopped {where} with its checkpoint "
            "written; continue it with resume=true (resume=auto in a -m sweep)"
        )

    def _restore(self, ckpts, pos, stage, k):
        errors = []
        ways = ["abstract"] if callable(getattr(stage, "abstract_state", None)) else []
        if getattr(getattr(stage, "learner", None), "copy_dtype", None) is not None:
            ways.append("without_copy")  # saved before agent.weight_copy existed: the copy is rebuilt
        for how in ways + ["init"] + (["chain"] if k > 0 else []):
            try:
                if how == "without_copy":
                    ts = stage.learner.kept(ckpts.restore(pos, stage.abstract_state_without_copy()))
                    log.info("resume: checkpoint %d holds no working copy of the weights; made from them", pos)
                    return ts
                template = self.template(stage, k, how)
                return ckpts.restore(pos, template)
            except Exception as e:  # a template of another structure: try the next
                errors.append(f"{how}: {type(e).__name__}: {e}")
        raise RuntimeError(
            f"cannot restore checkpoint {pos} of {self.dir} into stage {k}'s TrainState: " + " | ".join(errors)
        )

    def _title(self):
        return f"{self.s.task.name}  {self.s.method}  seed {self.s.run.seed}"

    def _at(self, meta) -> dict:
        return dict(
            env_steps=meta["env_steps"],
            total_env_steps=meta["steps_before"] + meta["env_steps"],
            updates=meta["updates"],
            wall_time=self._clock(),
            time=time.time(),
        )

    def _write(self, row: dict, extra: dict | None = None) -> dict:
        """Log ``row`` plus the keys of ``extra`` (the trainer's numbers) that it does not have."""
        for key, value in (extra or {}).items():
            row.setdefault(key, value)
        row = self._rlog.write(row)
        self._rows.append(row)
        return row

    def _last_eval(self, k):
        for r in reversed(self._rows):
            if r.get("event") == "eval" and r.get("stage") == k and r.get("task") == k:
                return r.get("reward_mean")
        return None

    def _save(self, ckpts, ts, meta):
        self._rlog.sync()
        meta["metrics_bytes"] = self._rlog.tell()
        meta["wall_time"] = self._clock()
        ckpts.save(meta["position"], ts, dict(meta))

    def _evaluate(self, stage, ts, k, meta):
        """The periodic tests of tasks 0..k, one after another; a row's ``seconds`` is its test's
        wall time."""
        said = []
        for i in self.tasks(k):
            t0 = time.monotonic()
            ev = stage.evaluate(ts, self.key(1, k, meta["env_steps"], i), i)
            seconds = time.monotonic() - t0  # (host values: the test has run)
            row = self._write(
                dict(
                    event="eval",
                    stage=k,
                    map=self.s.maps[k],
                    task=i,
                    task_map=self.s.maps[i],
                    **self._at(meta),
                    seconds=seconds,
                ),
                runlog.to_jsonable(dict(ev)),
            )
            said.append(f"{self.s.maps[i]} reward {_fmt(row.get('reward_mean'))} ± {_fmt(row.get('reward_std'))}")
        log.info("stage %d (%s) env step %d: test %s", k, self.s.maps[k], meta["env_steps"], "; ".join(said))

    def _final_test(self, stage, ts, k, i, meta):
        """The Table 1 test of task i after stage k. An SF-RL old task (i < k with task slots) is
        also tested with the other test-time equation (Eq. 8 live heads / Eq. 9 preserved heads),
        as event 'final_test_other_eq' rows: the table uses agent.old_task_eq, the other shows
        whether the old task's solution survives in the preserved head."""
        pre, tr = self.where(k)
        eqs = tuple(getattr(stage, "old_task_eqs", lambda task: ())(i))  # the configured one first
        for n, eq in enumerate(eqs or (None,)):
            out = stage.final_test(ts, i) if n == 0 else stage.final_test(ts, i, eq=eq)
            event = "final_test" if n == 0 else "final_test_other_eq"
            extra = {} if eq is None else {"old_task_eq": eq}
            for seed, r in zip(self.seeds(), self.per_seed(out)):
                self._write(
                    dict(
                        event=event,
                        stage=k,
                        map=self.s.maps[k],
                        task=i,
                        **self._at(meta),
                        test_map=self.s.maps[i],
                        pretrain_map=pre,
                        transfer_map=tr,
                        method=self.s.method,
                        seed=seed,
                        **extra,
                    ),
                    r,
                )

    def _prefetch(self, compiler, k: int):
        """Stage k, made now, its programs (for ``abstract_state()``, the shapes its TrainState
        will have) and its A* test queued behind the current stage's compiles: the worker threads
        compile them while the current stage trains, so stage k starts without waiting for XLA."""
        stage = self.stage(k)
        run = self.s.run
        env = self.env(k)
        compiler.submit_call(k, "astar", lambda: astar_test(env, run.test_seed, run.final_test_episodes))
        abstract = getattr(stage, "abstract_state", None)
        if callable(abstract):
            compiler.submit(stage, abstract(), self.tasks(k), k)
        return stage

    def _astar(self, k, meta):
        run = self.s.run
        stats = astar_test(self.env(k), run.test_seed, run.final_test_episodes)
        self._write(
            dict(
                event="astar",
                stage=k,
                map=self.s.maps[k],
                **self._at(meta),
                test_map=self.s.maps[k],
                pretrain_map=None,
                transfer_map=None,
                method="astar",
                seed=run.seed,
            ),
            stats,
        )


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


def _fmt(x) -> str:
    if isinstance(x, list):
        x = [v for v in x if v is not None]
        x = sum(x) / len(x) if x else None
    return "n/a" if x is None else f"{x:.3f}"


def _postfix(m: dict, last_eval) -> dict:
    out = {}
    for k in ("sf_td", "reward_loss", "dqn", "ce", "loss"):  # SF-RL Eq. 6 (Eq. 7 in omega stages), DQN, supervised
        if isinstance(m.get(k), (int, float)):
            out[k] = m[k]
            break
    if isinstance(last_eval, list):
        last_eval = sum(x for x in last_eval if x is not None) / max(1, len(last_eval))
    if isinstance(last_eval, (int, float)):
        out["test_reward"] = last_eval
    return out


# ---- the Hydra app --------------------------------------------------------------------------


def _fail(msg: str) -> None:
    print(f"sfjax.train: error: {msg}", file=sys.stderr)
    sys.exit(2)


def _task_function(cfg: DictConfig):
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    try:
        shard = _parse_shard(_plain(cfg.get("shard")))
        if shard is not None:
            if hc.mode != RunMode.MULTIRUN:
                raise ConfigError(f"shard={cfg.shard}: shards split a sweep; add -m")
            if hc.job.num % shard[1] != shard[0]:
                log.info("job %d: not in shard %d/%d, skipped", hc.job.num, *shard)
                return None
        if hc.mode == RunMode.MULTIRUN and isinstance(_plain(cfg.get("resume")), str) and cfg.resume != "auto":
            raise ConfigError(
                "resume=<path> continues one run; in a sweep use resume=auto (each job continues its own)"
            )
        return run(cfg)
    except ConfigError as e:
        _fail(str(e))
    except Stopped as e:
        log.warning("%s", e.msg)
        print(f"sfjax.train: {e.msg}", file=sys.stderr)
        raise


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides, multirun, skip = split_argv(argv)
    if not skip:
        try:
            check_overrides(overrides, multirun)
        except ConfigError as e:
            _fail(str(e))
    import hydra

    sys.argv = [sys.argv[0]] + argv
    hydra.main(version_base=None, config_path=CONFIG_DIR, config_name="config")(_task_function)()


if __name__ == "__main__":
    # Run the canonical module, not this __main__ copy: a trainer (or a test's fake one) that
    # imports sfjax.train then sees the functions the loop really calls.
    from sfjax.train import main as _main

    _main()
