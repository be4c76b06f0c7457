"""Composition and checking of the training config, before any compile.

Defaults live only in the dataclasses (``sfjax.agent.config``, and the CLI's own ``CheckpointConfig``
/ ``LogConfig`` here): ``TrainSchema``, generated from them, is registered in Hydra's ConfigStore as
``sfjax_schema`` and heads the defaults list of ``configs/config.yaml``, so OmegaConf type-checks
every value as it is merged. ``compose`` turns Hydra's and OmegaConf's errors into one line that names
the key and what it takes; ``build`` makes the checked dataclasses (``Setup``) of a composed config;
``check_overrides`` runs both for every job of a command line (of a sweep too) before the first job.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import itertools
import os
import types
import typing
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

from hydra import compose as hydra_compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ChoiceSweep
from hydra.errors import HydraException
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException, ValidationError

from sfjax import report
from sfjax.agent import config as C

CONFIG_DIR = os.environ.get("SFJAX_CONFIG_DIR", str(Path(__file__).resolve().parents[2] / "configs"))
CONFIG = "config.yaml"  # the resolved config in a run directory
GROUPS = ("agent", "task", "env", "preset")
TRAIN_KEYS = ("seed", "agent", "network", "run", "task", "env", "trainer")  # a run's identity (checked on resume)
TASK_EXTRA = ("stage_env_overrides",)  # task keys TaskConfig does not have: handled here


class ConfigError(ValueError):
    """A bad config; its message names the key and the valid choices."""


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    every_chunks: int = 25  # an orbax checkpoint every N chunks (and at every stage end)
    keep: int = 2  # the last N are kept


MEDIA = ("off", "plot", "video")
WANDB_MODES = ("online", "offline", "disabled")


@dataclasses.dataclass(frozen=True)
class LogConfig:
    progress: bool = True  # tqdm bar with steps/s and ETA (stderr)
    tensorboard: bool = True  # tensorboardX events under <run dir>/tb
    plots: bool = True  # learning-curve PNGs at the end of every stage
    # at every stage end, the final test's starts again with sfjax.eval (RUN_DIR/media/stage<k>_<map>):
    # off | plot (the trajectory PNG) | video (the PNG and an mp4 of episode 0); also to TensorBoard / W&B
    media: str = "plot"
    wandb: bool = False  # Weights & Biases: the TensorBoard scalars and the media (pip install 'sfjax[wandb]')
    wandb_project: str = "sfjax"
    wandb_entity: Optional[str] = None
    wandb_mode: str = "online"  # online | offline | disabled (the WANDB_MODE environment variable wins)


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


# ---- the schema: OmegaConf structured configs made from the dataclasses ----------------------


def _is_union(tp) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _node_type(tp):
    """``tp`` as a type OmegaConf checks: tuples become typed lists, Literal its values' type; a
    Union other than Optional[X], and any type OmegaConf does not know, become Any."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp in (tuple, list):
        return List[Any]
    if tp is dict:
        return Dict[str, Any]
    if origin in (tuple, list):
        return List[_node_type(args[0]) if args and args[-1] is ... or len(set(args)) == 1 else Any]
    if origin is dict:
        return Dict[str, _node_type(args[1]) if args else Any]
    if origin is typing.Literal:
        return _node_type(type(args[0])) if len({type(a) for a in args}) == 1 else Any
    if _is_union(tp):
        rest = [_node_type(a) for a in args if a is not type(None)]
        if len(rest) != 1 or typing.get_origin(rest[0]) is dict:  # OmegaConf cannot merge into a None mapping
            return Any
        return Optional[rest[0]]
    known = tp in (int, float, bool, str) or isinstance(tp, type) and issubclass(tp, enum.Enum)
    return tp if known or dataclasses.is_dataclass(tp) else Any


def schema(cls, extra: Sequence[tuple] = ()) -> type:
    """A mutable dataclass with ``cls``'s fields and defaults (``extra``: more (name, type, default))."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, (tuple, list, dict)):
            fields.append((f.name, _node_type(hints[f.name]), dataclasses.field(default_factory=lambda d=default: d)))
        else:
            fields.append((f.name, _node_type(hints[f.name]), default))
    return dataclasses.make_dataclass(cls.__name__ + "Schema", fields + list(extra))


SECTIONS = {
    "agent": C.AgentConfig,
    "network": C.NetworkConfig,
    "run": C.RunConfig,
    "task": C.TaskConfig,
    "checkpoint": CheckpointConfig,
    "log": LogConfig,
}
_SCHEMAS = {name: schema(cls) for name, cls in SECTIONS.items()}
_SCHEMAS["task"] = schema(C.TaskConfig, extra=[("stage_env_overrides", Optional[List[Any]], None)])  # TASK_EXTRA
_section = lambda name: (name, _SCHEMAS[name], dataclasses.field(default_factory=_SCHEMAS[name]))
TrainSchema = dataclasses.make_dataclass(
    "TrainSchema",
    [
        ("seed", int, 0),  # training seed (run.seed follows it); must differ from run.test_seed
        ("resume", Any, False),  # false | true (continue the run dir's run) | auto (continue or start) | a run dir
        ("shard", Optional[str], None),  # "i/n" in a -m sweep: only the jobs with job.num % n == i
        ("trainer", str, "sfjax.agent.trainer:make_stage"),  # import path of make_stage (tests inject a fake one)
        *map(_section, ("agent", "network", "run", "task")),
        ("env", Dict[str, Any], dataclasses.field(default_factory=dict)),  # make_env overrides (configs/env/)
        *map(_section, ("checkpoint", "log")),
    ],
)
TOP_KEYS = tuple(f.name for f in dataclasses.fields(TrainSchema))
ConfigStore.instance().store(name="sfjax_schema", node=TrainSchema)


def _schema_type(full_key: str):
    """The schema's type of ``full_key`` (``run.stage_steps[0]``), None where it has none."""
    tp = TrainSchema
    for part in full_key.replace("[", ".[").split("."):
        while _is_union(tp):  # Optional[X]
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        if part.startswith("["):
            tp = typing.get_args(tp)[0] if typing.get_origin(tp) is list else None
        elif dataclasses.is_dataclass(tp):
            tp = typing.get_type_hints(tp).get(part)
        else:
            return None
        if tp is None:
            return None
    return tp


def _describe(tp) -> str:
    names = {int: ("an integer", "integers"), float: ("a number", "numbers"), bool: ("true or false", "booleans")}
    names[str] = ("a string", "strings")
    args = typing.get_args(tp)
    if _is_union(tp):
        return _describe(next(a for a in args if a is not type(None))) + ", or null"
    if typing.get_origin(tp) is list:
        return f"a list of {names[args[0]][1]}" if args and args[0] in names else "a list"
    if typing.get_origin(tp) is dict or dataclasses.is_dataclass(tp):
        return "a mapping"
    return names.get(tp, ("a value of type " + getattr(tp, "__name__", str(tp)),))[0]


def _unknown_key(full_key: str) -> str:
    head, _, rest = full_key.partition(".")
    if not rest:
        groups = f"(config groups: {', '.join(GROUPS)})"
        return f"unknown key {full_key!r}; valid top-level keys: {', '.join(TOP_KEYS)} {groups}"
    if head == "env" or head == "task" and rest.startswith("env_overrides."):
        return f"unknown env key {full_key!r}; valid keys (sfjax.mazes.env.config_keys()): {', '.join(_env_keys())}"
    tp = _schema_type(head)
    valid = [f.name for f in dataclasses.fields(tp)] if dataclasses.is_dataclass(tp) else []
    return f"unknown key {full_key!r}; valid keys of {head}: {', '.join(valid)}"


def explain(e: BaseException) -> str:
    """One line for a Hydra / OmegaConf error: the key, and what it takes."""
    for err in (e, e.__cause__):
        key = getattr(err, "full_key", None)
        if isinstance(err, (ConfigKeyError, ConfigAttributeError)) and key:
            return _unknown_key(key)
        if isinstance(err, ValidationError) and key:
            tp = _schema_type(key)
            if tp is not None:
                return f"{key}={_plain(err.value)!r}: expected {_describe(tp)}"
    msg = str(e) + (f" {e.__cause__}" if e.__cause__ is not None and str(e.__cause__) not in str(e) else "")
    return " ".join(msg.split())


# ---- resolvers of configs/config.yaml's hydra: section and of the depth tasks ---------------


def _run_dir(resume, default):
    """hydra.run.dir: ``resume=/path`` continues that run in place."""
    if isinstance(resume, str) and resume not in ("auto", "true", "false"):
        return os.path.abspath(os.path.expanduser(resume))
    return default


def _skipped(shard, job_num) -> bool:
    try:
        s = parse_shard(shard)
    except ConfigError:
        return False  # the task function reports it
    return s is not None and int(job_num) % s[1] != s[0]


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


RESOLVERS = {
    "sfjax_run_dir": _run_dir,
    "sfjax_suffix": lambda override_dirname: f",{override_dirname}" if override_dirname else "",
    # hydra.sweep.subdir: jobs of other shards get no directory of their own
    "sfjax_job_subdir": lambda shard, job_num, default: "" if _skipped(shard, job_num) else default,
    "sfjax_output_subdir": _output_subdir,
    # depth tasks: 5e-5 for the RL agents (paper, Sec. V-B), the supervised learner keeps 2.5e-4
    "sfjax_depth_lr": lambda kind: 2.5e-4 if kind == "supervised" else 5.0e-5,
}
for _name, _fn in RESOLVERS.items():
    OmegaConf.register_new_resolver(_name, _fn, replace=True)


# ---- Hydra's Compose API, and the command line's checks --------------------------------------


def _parse(overrides: Sequence[str]) -> list:
    try:
        return OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as e:
        raise ConfigError(" ".join(str(e).split())) from None


def _integral(x):
    return int(x) if isinstance(x, float) and x.is_integer() else x


def integer_literals(overrides: Sequence[str]) -> list[str]:
    """``overrides`` with integral floats (``run.steps_per_stage=1e4``, ``[1e3,2000]``) written as
    integers where the schema wants integers (Hydra's grammar reads 1e4 as a float)."""
    out = []
    for line, o in zip(overrides, _parse(overrides)):
        tp = _schema_type(o.key_or_group)
        ints = tp is int or typing.get_args(tp)[:1] == (int,) or List[int] in typing.get_args(tp)
        v = o.value() if ints and o.value_type is not None else None
        values = v.list if isinstance(v, ChoiceSweep) and v.simple_form else [v]
        number = lambda x: isinstance(x, (int, float))
        if ints and all(number(x) or isinstance(x, list) and all(map(number, x)) for x in values):
            render = lambda x: (
                f"[{','.join(str(_integral(y)) for y in x)}]" if isinstance(x, list) else str(_integral(x))
            )
            line = f"{line.split('=', 1)[0]}={','.join(render(x) for x in values)}"
        out.append(line)
    return out


def compose(overrides: Sequence[str] = ()) -> DictConfig:
    """``configs/config.yaml`` with ``overrides`` (Hydra's Compose API), errors as ConfigError."""
    try:
        overrides = integer_literals(overrides)
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None, job_name="train"):
            return hydra_compose(config_name="config", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as e:
        raise ConfigError(explain(e)) from None


def group_options(group: str) -> list[str]:
    d = os.path.join(CONFIG_DIR, group)
    return sorted(f[:-5] for f in os.listdir(d) if f.endswith(".yaml")) if os.path.isdir(d) else []


def _jobs(parsed) -> list[list[str]]:
    """The jobs of a sweep (Hydra's basic sweeper's cartesian product); [] where a sweep cannot be
    expanded without the config (glob): Hydra's compose of each job checks those."""
    try:
        axes = [
            [f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()]
            if o.is_sweep_override()
            else [o.input_line]
            for o in parsed
        ]
    except Exception:  # noqa: BLE001
        return []
    return [list(job) for job in itertools.product(*axes)]


def check_overrides(overrides: Sequence[str], multirun: bool = False) -> None:
    """Refuse bad command-line overrides with the valid choices; with ``multirun`` compose and
    check every job of the sweep, so that job 7 cannot fail after jobs 0-6 trained for hours."""
    parsed = [o for o in _parse(overrides) if o.key_or_group.split(".")[0].split("/")[0] != "hydra"]
    for o in parsed:
        key = o.key_or_group
        if o.is_sweep_override() and not multirun:
            raise ConfigError(f"{o.input_line!r} is a sweep: add -m (multirun) to run one job per value")
        if key in GROUPS:
            valid = group_options(key)
            for v in list(o.sweep_string_iterator()) if o.is_sweep_override() else [o.get_value_element_as_str()]:
                if v not in valid and not (key == "preset" and str(v) in ("null", "None")):
                    hint = (
                        " (or make a task file in configs/task/ listing maps or layout files)" if key == "task" else ""
                    )
                    raise ConfigError(f"unknown {key} {v!r}; valid {key}s: {', '.join(valid)}{hint}")
    for job in _jobs(parsed) if multirun else [[o.input_line for o in parsed]]:
        build(compose(job))


# ---- config -> dataclasses ------------------------------------------------------------------


def _plain(node):
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _frozen(x):
    if isinstance(x, (list, tuple)):
        return tuple(_frozen(v) for v in x)
    if isinstance(x, dict):
        return {k: _frozen(v) for k, v in x.items()}
    return x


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
    for k in d:
        if str(k).split(".")[-1] not in keys:
            raise ConfigError(
                f"unknown env key {where}.{k}; valid keys (sfjax.mazes.env.config_keys()): {', '.join(keys)}"
            )
    return _frozen(d)


def import_trainer(path: str) -> Callable:
    """``make_stage`` from ``package.module:name`` (the config's ``trainer``)."""
    mod, _, attr = path.partition(":") if ":" in path else path.rpartition(".")
    try:
        return getattr(importlib.import_module(mod), attr)
    except ModuleNotFoundError as e:
        if e.name and mod.startswith(e.name):
            raise ConfigError(f"trainer={path!r}: module {mod!r} not found") from None
        raise
    except AttributeError:
        raise ConfigError(f"trainer={path!r}: {mod} has no {attr!r}") from None


def parse_shard(shard):
    if shard in (None, "", "null"):
        return None
    try:
        i, n = (int(x) for x in str(shard).split("/"))
    except ValueError:
        i, n = 0, 0
    if not 0 <= i < n:
        raise ConfigError(f"shard={shard!r}: expected 'i/n' with 0 <= i < n, e.g. shard=0/4")
    return i, n


def _maps() -> list[str]:
    from sfjax.mazes.layout import registered

    return registered()


def build(cfg) -> Setup:
    """The composed config (or a saved run's, a plain mapping) as checked dataclasses; raises
    ConfigError with the valid choices."""
    d = _plain(cfg) if isinstance(cfg, DictConfig) else dict(cfg)
    try:
        node = OmegaConf.merge(OmegaConf.structured(TrainSchema), {k: v for k, v in d.items() if k != "hydra"})
        if node.run.seed != node.seed:
            raise ConfigError(
                f"run.seed={node.run.seed} differs from seed={node.seed}: set the seed with seed=N (run.seed follows it)"
            )
        values = {name: OmegaConf.to_container(node[name], resolve=True) for name in (*SECTIONS, "env")}
    except OmegaConfBaseException as e:
        raise ConfigError(explain(e)) from None
    made = {}
    for name, cls in SECTIONS.items():
        own = {f.name for f in dataclasses.fields(cls)}
        made[name] = cls(**{k: _frozen(v) for k, v in values[name].items() if k in own})
    agent, net, run, task = made["agent"], made["network"], made["run"], made["task"]
    ckpt = made["checkpoint"]
    for key, value, valid in (
        ("media", made["log"].media, MEDIA),
        ("wandb_mode", made["log"].wandb_mode, WANDB_MODES),
    ):
        if value not in valid:
            raise ConfigError(f"log.{key}={value!r}: expected one of {', '.join(valid)}")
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
    for where, n in [(f"run.{k}", getattr(run, k)) for k in ("eval_steps", "eval_envs", "final_test_episodes")] + [
        (f"checkpoint.{k}", getattr(ckpt, k)) for k in ("every_chunks", "keep")
    ]:
        if n < 1:
            raise ConfigError(f"{where} must be >= 1, got {n}")
    if run.test_seed in range(run.seed, run.seed + run.num_seeds):
        raise ConfigError(
            f"seed={run.seed} (with run.num_seeds={run.num_seeds}) includes run.test_seed={run.test_seed}: "
            "the final test's seed is never used in training; choose another seed or run.test_seed"
        )
    maps, sources, overrides, shapes = _stages(task, values["task"].get("stage_env_overrides"), values["env"])
    n_up = len(net.decoder_features) + 1
    if agent.kind == "sf_rl" and shapes[0][0] % 2**n_up:
        raise ConfigError(
            f"image_size={shapes[0][0]} is not divisible by 2^{n_up}: the decoder has {n_up} "
            f"up-sampling layers (network.decoder_features={list(net.decoder_features)}); use fewer widths "
            "or another image size"
        )
    resume = False if d.get("resume") is None else node.resume
    if not isinstance(resume, (bool, str)):
        raise ConfigError(f"resume={resume!r}: expected false, true, auto or the path of a run directory")
    if isinstance(resume, str) and resume not in ("auto", "true", "false"):
        # Refused here, before Hydra's app would create hydra.run.dir (= this path, _run_dir).
        if not os.path.isdir(os.path.expanduser(resume)):
            raise ConfigError(
                f"resume={resume!r}: no such run directory (valid: false, true, auto or the path of an existing "
                "run directory)"
            )
    return Setup(
        agent=agent,
        net=net,
        run=run,
        task=task,
        checkpoint=ckpt,
        log=made["log"],
        maps=tuple(maps),
        sources=tuple(sources),
        env_overrides=tuple(overrides),
        method=report.method_name(agent.kind, agent.transfer, dataclasses.asdict(agent)),
        trainer=node.trainer,
        resume=resume,
        shard=parse_shard(node.shard),
    )


def _stages(task: C.TaskConfig, per_stage, env: dict) -> tuple[list, list, list, list]:
    """(layout name, make_env source, make_env overrides, observation shape) of each stage. The
    overrides: task-wide, per stage, then the env group / command line (null = not set)."""
    from sfjax.mazes import env as env_lib, layout as layout_lib

    if per_stage is not None and (not isinstance(per_stage, list) or len(per_stage) != len(task.stages)):
        raise ConfigError(
            f"task.stage_env_overrides must be a list of {len(task.stages)} mappings (or nulls), "
            f"one per stage of {list(task.stages)}; got {per_stage!r}"
        )
    base = _env_dict("task.env_overrides", task.env_overrides)
    top = _env_dict("env", {k: v for k, v in env.items() if v is not None})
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
    return maps, sources, overrides, shapes


# Options removed from the config, each with the one behaviour kept: a run's saved config.yaml
# that still names one (resume, sfjax.pose, report --compare) is read where it holds that value,
# refused otherwise. agent.sf_reward_pairing: SF-RL's reward on arrival (docs/DESIGN.md);
# agent.sf_omega_weight: Eq. 6 as the paper writes it (docs/notes/map4_cpu_surrogate.md).
RETIRED = {
    "agent": {"adam_impl": "optax", "sf_reward_pairing": "arrival", "sf_omega_weight": 0.0},
    "network": {"encoder_impl": None},
    "run": {"eval_tasks_together": False},
}


def drop_retired(sections: dict) -> dict:
    """A saved run config's sections without the ``RETIRED`` keys that hold the behaviour kept;
    ConfigError for one that asks for another."""
    out = dict(sections)
    for name, retired in RETIRED.items():
        d = out.get(name)
        if not isinstance(d, dict) or not retired.keys() & d.keys():
            continue
        for key in sorted(retired.keys() & d.keys()):
            if d[key] != retired[key]:
                raise ConfigError(
                    f"{name}.{key}={d[key]!r}: this option was removed; a config may name it only with "
                    f"{retired[key]!r}, the behaviour that was kept"
                )
        out[name] = {k: v for k, v in d.items() if k not in retired}
    return out


def train_config(cfg) -> dict:
    """The resolved sections that define a run (written to <run dir>/config.yaml)."""
    d = _plain(cfg) if isinstance(cfg, DictConfig) else dict(cfg)
    return {k: d.get(k) for k in TRAIN_KEYS}
