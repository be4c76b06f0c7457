"""Trained policies as small files: the network's parameters of every stage, without the replay.

    RUN_DIR/policy/stage<k>/policy.json      the configs, the maps (task i -> map), shapes, a checksum
    RUN_DIR/policy/stage<k>/params.msgpack   flax.serialization bytes: {'params', 'memory'}

``sfjax.train`` writes stage k's export at the end of the stage, after its final tests and before
its checkpoint (so a resumed run never skips one): ``TrainState.params`` (SF-RL: φ, the
ψ heads of every task slot, ω, B; DQN / supervised: the Q network) and ``TrainState.memory``
(SF-RL: the old tasks' preserved ψ and ω heads that Eq. 9 reads), with the seed axis of vmapped
seeds; what only training reads is left out (``TRAINING_ONLY_PARAMS``, ``TRAINING_ONLY_MEMORY``).
The directory is written under a temporary name and renamed into place: a crash leaves the old
export or none, never half of one.

    pol = sfjax.load_policy(run_dir)                 # the last stage, its current task, seed 0
    pol = sfjax.load_policy(run_dir, task="map1")    # an old task: agent.old_task_eq (Eq. 8 / 9)
    env = pol.make_env()
    a = jax.jit(pol.policy)(obs, rng)               # obs [*obs_shape] -> int32 []; [N, ...] -> [N]

The policy is the final test's (``Stage.final_test``): ``learner.q_task`` of the stage's learner
(update.py), then ``acting.eps_greedy`` with ε = ``epsilon`` (0: greedy).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import tempfile
import types
from typing import Any, Callable, Optional, Union

import numpy as np

FORMAT = 1
EXPORT_DIR = "policy"
CONFIG_FILE = "policy.json"
ARRAYS_FILE = "params.msgpack"


# What no test-time value reads (``learner.q_task``), left out of an export: the SF-RL decoder
# (reconstruction, Eq. 7) and the old tasks' θ_φ snapshots (the targets of Eq. 11).
TRAINING_ONLY_PARAMS = ("decoder",)
TRAINING_ONLY_MEMORY = ("phi",)


class PolicyExportError(ValueError):
    """A policy export that cannot be read: missing, partial or damaged (the message names the file)."""


def stage_dir(run_dir: Union[str, os.PathLike], k: int) -> str:
    return os.path.join(os.fspath(run_dir), EXPORT_DIR, f"stage{k}")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fsync_write(path: str, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def export_stage(run_dir, k: int, setup, ts, env, tasks) -> str:
    """Writes stage k's export of the TrainState ``ts`` into ``stage_dir(run_dir, k)``; returns it.

    ``setup``: the run's ``sfjax.cli.compose.Setup`` (agent, net, run, maps, sources, env_overrides,
    method); ``env``: stage k's env (its observation shape, dtype and action count); ``tasks``: the
    task indices stage k's network can be tested on (``Loop.tasks(k)``)."""
    import flax.serialization
    import jax

    from sfjax import runlog

    tree = {"params": {key: v for key, v in ts.params.items() if key not in TRAINING_ONLY_PARAMS}}
    if ts.memory is not None:
        memory = flax.serialization.to_state_dict(ts.memory)
        tree["memory"] = {key: v for key, v in memory.items() if key not in TRAINING_ONLY_MEMORY}
    data = flax.serialization.msgpack_serialize(jax.device_get(tree))
    run = setup.run
    meta = dict(
        format=FORMAT,
        stage=k,
        tasks=[int(i) for i in tasks],
        maps=list(setup.maps[: k + 1]),
        sources=list(setup.sources[: k + 1]),
        env_overrides=[runlog.to_jsonable(dict(o)) for o in setup.env_overrides[: k + 1]],
        method=setup.method,
        num_seeds=run.num_seeds,
        seeds=[run.seed + i for i in range(run.num_seeds)],
        observation_shape=[int(n) for n in env.observation_shape],
        obs_dtype=np.dtype(env.obs_dtype).name,
        num_actions=int(env.num_actions),
        eps_eval=runlog.to_jsonable(jax.device_get(ts.hp["eps_eval"])),
        agent=runlog.to_jsonable(dataclasses.asdict(setup.agent)),
        network=runlog.to_jsonable(dataclasses.asdict(setup.net)),
        run=runlog.to_jsonable(dataclasses.asdict(run)),
        arrays=dict(file=ARRAYS_FILE, bytes=len(data), sha256=_sha256(data)),
    )
    final = stage_dir(run_dir, k)
    root = os.path.dirname(final)
    os.makedirs(root, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=root, prefix=f".stage{k}.tmp-")
    try:
        os.chmod(tmp, 0o755)  # mkdtemp's 0700 would keep the export from others who read the run
        _fsync_write(os.path.join(tmp, ARRAYS_FILE), data)
        _fsync_write(os.path.join(tmp, CONFIG_FILE), (json.dumps(meta, indent=1) + "\n").encode())
        old = None
        if os.path.exists(final):  # a resumed run writes the stage again
            old = tempfile.mkdtemp(dir=root, prefix=f".stage{k}.old-")
            os.rename(final, os.path.join(old, "x"))
        os.rename(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


# ---- loading ---------------------------------------------------------------------------------


def _read_export(path: str) -> tuple[dict, bytes]:
    """(policy.json's dict, the checked array bytes) of the export directory ``path``."""
    cfg_path = os.path.join(path, CONFIG_FILE)
    try:
        with open(cfg_path, "rb") as f:
            meta = json.loads(f.read())
        arrays = meta["arrays"]
        if meta.get("format") != FORMAT:
            raise PolicyExportError(f"{cfg_path}: export format {meta.get('format')!r}, this sfjax reads {FORMAT}")
    except PolicyExportError:
        raise
    except FileNotFoundError:
        raise PolicyExportError(f"{cfg_path}: missing (not a policy export, or a partial one)") from None
    except (ValueError, KeyError, TypeError) as e:
        raise PolicyExportError(f"{cfg_path}: damaged policy export ({type(e).__name__}: {e})") from None
    arr_path = os.path.join(path, arrays["file"])
    try:
        with open(arr_path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise PolicyExportError(f"{arr_path}: missing (a partial policy export)") from None
    if len(data) != arrays["bytes"] or _sha256(data) != arrays["sha256"]:
        raise PolicyExportError(
            f"{arr_path}: damaged policy export ({len(data)} bytes, sha256 {_sha256(data)[:12]}; "
            f"{CONFIG_FILE} says {arrays['bytes']} bytes, sha256 {arrays['sha256'][:12]})"
        )
    return meta, data


def _stages(run_dir: str) -> list[int]:
    root = os.path.join(run_dir, EXPORT_DIR)
    names = os.listdir(root) if os.path.isdir(root) else []
    return sorted(int(m.group(1)) for m in (re.fullmatch(r"stage(\d+)", n) for n in names) if m)


def _config(cls, values: dict):
    """A config dataclass from policy.json's dict (lists back to tuples; keys it lacks: defaults)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in names})


def _task_index(task, maps: list, tasks: list, where: str) -> int:
    if task is None:
        return None
    if isinstance(task, str):
        hits = [i for i in tasks if maps[i] == task]
        if not hits:
            raise ValueError(f"{where}: no learned task on map {task!r} (tasks: {_tasks_text(maps, tasks)})")
        return hits[-1]
    return int(task)


def _tasks_text(maps, tasks) -> str:
    return ", ".join(f"{i} {maps[i]}" for i in tasks)


def _resolve(path: str, task, stage) -> str:
    """The export directory for ``path`` (an export, or a run directory) and ``task`` / ``stage``."""
    if os.path.exists(os.path.join(path, CONFIG_FILE)) or not os.path.isdir(os.path.join(path, EXPORT_DIR)):
        return path
    stages = _stages(path)
    if not stages:
        raise PolicyExportError(f"{os.path.join(path, EXPORT_DIR)}: no stage<k> export (no stage finished yet)")
    if stage is not None:
        if int(stage) not in stages:
            raise PolicyExportError(f"{stage_dir(path, int(stage))}: missing (exported stages: {stages})")
        return stage_dir(path, int(stage))
    if task is None:
        return stage_dir(path, stages[-1])
    # the last stage whose network was tested on task (every later stage with transfer, else its own)
    for k in reversed(stages):
        meta, _ = _read_export(stage_dir(path, k))
        i = _task_index(task, meta["maps"], meta["tasks"], stage_dir(path, k))
        if i in meta["tasks"]:
            return stage_dir(path, k)
    raise ValueError(f"{path}: no exported stage learned task {task!r}")


@dataclasses.dataclass(frozen=True)
class Policy:
    """A loaded policy export. ``policy(obs, rng) -> action`` (jit-able; obs [*obs_shape] or
    [N, *obs_shape]); ``q_values(obs [N, ...]) -> [N, A]``, the values it is greedy on."""

    policy: Callable
    q_values: Callable
    task: int
    task_map: str
    stage: int
    seed: int  # the seed's label (run.seed + its index)
    eq: Optional[int]  # Eq. 8 / 9 for an SF-RL old task, else None
    epsilon: float
    params: Any
    memory: Any
    agent: Any
    network: Any
    env_source: str
    env_overrides: dict
    observation_shape: tuple
    obs_dtype: str
    num_actions: int
    path: str
    # q_values with the parameters as arguments: apply(params, memory, obs [N, ...]) -> [N, A], for
    # a jitted program that takes them instead of baking them in as constants (sfjax.eval)
    apply: Optional[Callable] = None

    @property
    def env_config(self) -> dict:
        """``sfjax.make_env(env_config['source'], **env_config['overrides'])`` is the task's env."""
        return dict(source=self.env_source, overrides=dict(self.env_overrides))

    def make_env(self):
        from sfjax.mazes import make_env

        return make_env(self.env_source, **self.env_overrides)


def load_policy(
    run_dir_or_export: Union[str, os.PathLike],
    task: Union[int, str, None] = None,
    stage: Optional[int] = None,
    seed: int = 0,
    *,
    epsilon: float = 0.0,
    eq: Optional[int] = None,
) -> Policy:
    """The trained policy of ``task`` (index or map name; default: the stage's current task) from
    ``stage``'s export (default: the last exported stage that learned the task) of a run directory,
    or from one export directory (``RUN_DIR/policy/stage<k>``). ``seed``: the index of a vmapped
    seed (0 .. num_seeds - 1). ``epsilon``: ε of ε-greedy (0, the paper's test: greedy). ``eq``: 8
    or 9 for an SF-RL old task, instead of the run's agent.old_task_eq. Reads no replay."""
    import flax.serialization
    import jax
    import jax.numpy as jnp

    from sfjax.agent import acting
    from sfjax.agent import config as C
    from sfjax.agent import tasks as tasks_lib
    from sfjax.agent import trainer

    path = _resolve(os.fspath(run_dir_or_export), task, stage)
    meta, data = _read_export(path)
    k, maps, learned = meta["stage"], meta["maps"], meta["tasks"]
    i = k if task is None else _task_index(task, maps, learned, path)
    if i not in learned:
        raise ValueError(
            f"{path}: stage {k}'s network was not tested on task {task!r} (tasks: {_tasks_text(maps, learned)})"
        )
    S = meta["num_seeds"]
    if not 0 <= seed < S:
        raise ValueError(f"{path}: seed must be a seed index in 0..{S - 1}, got {seed}")
    agent, net = _config(C.AgentConfig, meta["agent"]), _config(C.NetworkConfig, meta["network"])
    shape = tuple(meta["observation_shape"])
    model = trainer.build_model(
        agent, net, types.SimpleNamespace(num_actions=meta["num_actions"], observation_shape=shape)
    )
    learner = trainer.make_learner(agent, model, k, jnp.zeros((1,) + shape, meta["obs_dtype"]))
    eqs = trainer.old_task_eqs(learner, i, k)
    if eq is not None and eq not in eqs:
        raise ValueError(f"{path}: eq={eq} is not one of {eqs} for task {i} of stage {k}")
    eq = (eq or eqs[0]) if eqs else None
    try:
        tree = flax.serialization.msgpack_restore(data)
    except Exception as e:
        raise PolicyExportError(f"{os.path.join(path, ARRAYS_FILE)}: unreadable ({type(e).__name__}: {e})") from None
    pick = (lambda x: jnp.asarray(x[seed])) if S > 1 else jnp.asarray
    params = jax.tree_util.tree_map(pick, tree["params"])
    memory = None
    if "memory" in tree:
        kept = jax.tree_util.tree_map(pick, tree["memory"])
        memory = tasks_lib.TaskMemory(**{key: None for key in TRAINING_ONLY_MEMORY}, **kept)

    def apply(params, memory, obs):
        return learner.q_task(params, memory, obs, i, k, eq=eq)

    def q_values(obs):
        return apply(params, memory, obs)

    def policy(obs, rng):
        obs = jnp.asarray(obs)
        one = obs.ndim == len(shape)
        a = acting.eps_greedy(rng, q_values(obs[None] if one else obs), epsilon)
        return a[0] if one else a

    return Policy(
        policy=policy,
        q_values=q_values,
        task=i,
        task_map=maps[i],
        stage=k,
        seed=meta["seeds"][seed],
        eq=eq,
        epsilon=float(epsilon),
        params=params,
        memory=memory,
        agent=agent,
        network=net,
        env_source=meta["sources"][i],
        env_overrides=dict(meta["env_overrides"][i]),
        observation_shape=shape,
        obs_dtype=meta["obs_dtype"],
        num_actions=meta["num_actions"],
        path=path,
        apply=apply,
    )
