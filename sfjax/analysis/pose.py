"""Does φ encode the robot's pose? The representation analysis of the paper (Sec. V-E, Fig. 7).

    python -m sfjax.analysis.pose RUN_DIR [--stage K] [--map NAME] [--episodes N] [--out DIR] [--seed S]
    python -m sfjax.pose RUN_DIR ...   (the same: ``sfjax/pose.py`` names this module)

The paper "extract[s] features φ^k_s for all states along collected optimal trajectories and
regress[es] the ground truth poses of the robot ... using a neural network with two hidden layers
(128 units each)", and overlays true and predicted poses of a held-out example. This module does
that for a run directory written by ``python -m sfjax.train``:

1. the run's ``config.yaml`` through ``sfjax.cli.compose.build`` (the run's own Setup), stage K's
   ``Stage`` from the run's trainer, and the latest checkpoint of stage K restored the way the
   training loop restores it (``sfjax.cli.loop.Loop.restore``: orbax into ``Stage.abstract_state()``),
   then passed through ``Stage.restore_checkpoint`` (shape and dtype of every leaf checked);
   ``--restore params`` reads params alone (orbax partial restore, for runs whose replay buffer
   does not fit in host memory). With ``run.num_seeds > 1`` seed ``--seed-index`` (default 0).
2. ``--episodes`` A* episodes (``rollout.astar_policy``, replanning from the true pose) from
   random starts drawn with ``--seed`` on the stage's map (or ``--map``), each run until it reaches
   the goal or ``--max-steps``; every state of every episode (the start to the goal state
   included) is a sample: observation stack and true pose ``state.info['pose']`` = (x, y, yaw).
   Episodes, not samples, are split into a training and a held-out set (``--heldout`` 0.2):
   consecutive states of one trajectory never straddle the split.
3. φ is the output of the network's ``params['phi']`` encoder (``SFNetwork.phi``; for DQN and the
   supervised learner the same module, with its ReLU on the 512 units). A two-hidden-layer MLP
   (128, 128, ReLU; Adam, ``--mlp-steps`` minibatch steps, one jitted ``lax.scan``) maps
   standardised φ to (x, y, cos yaw, sin yaw) (x, y standardised too; mean squared error).
   Controls: the same MLP on φ of a network of the same architecture freshly initialised with the
   trainer's own init (``stage.learner.init_params``), and the mean training pose (its
   circular-mean heading).
4. ``pose.json`` (every number, the command line, the run dir, stage, map, checkpoint and sample
   counts) and ``pose.png`` (the maze from above with true vs predicted positions of held-out
   samples joined by segments, headings as arrows, for the learned and the random φ; predicted vs
   true yaw) in ``--out`` (default: the run dir).

Held-out errors: position RMSE, median and mean Euclidean error (m), heading median and mean
absolute angular error (degrees, prediction ``atan2(sin, cos)``). ``data.heldout_lattice_seen``
is the fraction of held-out samples whose lattice state (cell, heading) also occurs in the
training episodes: A* episodes on a small maze revisit the same states, so held-out here means
"another trajectory", not "an unseen place".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np

from sfjax import media

OUT_JSON, OUT_PNG = "pose.json", "pose.png"
TARGETS = ("x", "y", "cos_yaw", "sin_yaw")


class PoseError(ValueError):
    """A bad argument or run directory; the message says what and the valid choices."""


# ---- the run ----------------------------------------------------------------------------------


@dataclasses.dataclass
class LoadedRun:
    """Stage ``k`` of a run with the parameters of one seed."""

    run_dir: str
    setup: Any  # sfjax.cli.compose.Setup
    k: int
    stage: Any  # the trainer's Stage of stage k
    params: Any  # params of seed ``seed_index`` (no seed axis)
    position: int  # the checkpoint's loop position
    meta: dict  # the checkpoint's loop meta (env_steps, stage_done, ...)
    seed_index: int
    restore: str


def read_setup(run_dir: str):
    """The run's ``sfjax.cli.compose.Setup`` from its ``config.yaml`` (as ``resume`` reads it)."""
    from omegaconf import OmegaConf

    from sfjax.cli import compose as cli

    path = os.path.join(run_dir, cli.CONFIG)
    if not os.path.exists(path):
        raise PoseError(f"{run_dir}: no {cli.CONFIG}; expected a run directory written by python -m sfjax.train")
    saved = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    cfg = cli.drop_retired({k: saved[k] for k in cli.TRAIN_KEYS if saved.get(k) is not None})
    try:
        return cli.build(cfg)
    except cli.ConfigError as e:
        raise PoseError(f"{path}: {e}") from None


def checkpoints_by_stage(ckpts) -> dict[int, tuple[int, dict]]:
    """{stage: (position, meta) of its latest checkpoint}."""
    out: dict[int, tuple[int, dict]] = {}
    for pos in sorted(ckpts.all()):
        meta = ckpts.meta(pos)
        out[int(meta["stage"])] = (pos, meta)
    return out


def _restore_params_only(run_dir: str, position: int, stage) -> Any:
    """params alone from checkpoint ``position`` (orbax partial restore into the stage's abstract
    params: the replay buffer, env states and optimiser states are never read)."""
    import jax
    import orbax.checkpoint as ocp

    from sfjax import checkpoints as ck

    abstract = stage.abstract_state().params
    target = {"params": ck._abstract(abstract)}
    path = os.path.join(run_dir, "checkpoints", str(position), "state")
    if not os.path.isdir(path):
        raise PoseError(
            f"--restore params: no {path} (a checkpoint layout this module does not know; use --restore full)"
        )
    out = ocp.PyTreeCheckpointer().restore(
        path,
        args=ocp.args.PyTreeRestore(
            item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target), partial_restore=True
        ),
    )["params"]
    flat_a, tree_a = jax.tree_util.tree_flatten_with_path(abstract)
    flat_o, tree_o = jax.tree_util.tree_flatten_with_path(out)
    if tree_a != tree_o:
        raise PoseError(f"checkpoint {position}: its params tree differs from the stage's")
    for (p, a), (_, x) in zip(flat_a, flat_o):
        if x.shape != a.shape or x.dtype != a.dtype:
            raise PoseError(
                f"checkpoint {position}: params{jax.tree_util.keystr(p)} is {x.shape} {x.dtype}, "
                f"the stage needs {a.shape} {a.dtype}"
            )
    return jax.tree_util.tree_map(lambda x: jax.numpy.asarray(np.asarray(x)), out)


def load_run(run_dir: str, stage: int | None = None, seed_index: int = 0, restore: str = "full") -> LoadedRun:
    """Stage ``stage`` (default: the stage of the latest checkpoint) of the run in ``run_dir``.

    restore='full': the whole TrainState, as the training loop's resume restores it, then
    ``Stage.restore_checkpoint``; 'params': the params alone (partial restore).
    """
    import jax

    from sfjax.checkpoints import Checkpoints
    from sfjax.cli.compose import import_trainer
    from sfjax.cli.loop import Loop

    run_dir = os.path.abspath(os.path.expanduser(run_dir))
    if not os.path.isdir(run_dir):
        raise PoseError(f"{run_dir}: no such run directory")
    if restore not in ("full", "params"):
        raise PoseError(f"restore={restore!r}: expected 'full' or 'params'")
    setup = read_setup(run_dir)
    cdir = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(cdir) or not os.listdir(cdir):
        raise PoseError(
            f"{run_dir}: no checkpoints yet (they are written every checkpoint.every_chunks chunks "
            "and at every stage end)"
        )
    n = setup.run.num_seeds
    if not 0 <= seed_index < n:
        raise PoseError(
            f"--seed-index {seed_index}: the run has run.num_seeds={n} (seeds "
            f"{setup.run.seed}..{setup.run.seed + n - 1}, indices 0..{n - 1})"
        )
    ckpts = Checkpoints(cdir, keep=10**6)  # read only: never let the manager's retention touch the run
    try:
        have = checkpoints_by_stage(ckpts)
        if not have:
            raise PoseError(f"{run_dir}: no checkpoints yet")
        k = max(have) if stage is None else int(stage)
        if k not in have:
            raise PoseError(
                f"--stage {k}: the run has checkpoints of stage(s) "
                f"{', '.join(f'{s} ({setup.maps[s]}, position {p})' for s, (p, _) in sorted(have.items()))}"
                f"; stages of the task: {', '.join(f'{i} {m}' for i, m in enumerate(setup.maps))}"
                " (checkpoint.keep limits how many are kept)"
            )
        position, meta = have[k]
        loop = Loop(setup, import_trainer(setup.trainer), run_dir)
        st = loop.stage(k)
        for attr in ("model", "learner", "abstract_state", "restore_checkpoint"):
            if not hasattr(st, attr):
                raise PoseError(
                    f"the run's trainer {setup.trainer!r} makes stages without .{attr}; "
                    "sfjax.pose needs sfjax.agent.trainer's Stage"
                )
        if restore == "full":
            from sfjax.agent.trainer import checkpoint_tree

            ts = loop.restore(ckpts, position, st, k)
            params = st.restore_checkpoint(checkpoint_tree(ts)).params
            del ts
        else:
            params = _restore_params_only(run_dir, position, st)
    finally:
        ckpts.close()
    if n > 1:
        params = jax.tree_util.tree_map(lambda x: x[seed_index], params)
    return LoadedRun(
        run_dir=run_dir,
        setup=setup,
        k=k,
        stage=st,
        params=params,
        position=int(position),
        meta=dict(meta),
        seed_index=seed_index,
        restore=restore,
    )


# ---- features ---------------------------------------------------------------------------------


def encoder_of(model):
    """The ``params['phi']`` module of an SFNetwork / DQNNetwork / SupervisedNetwork."""
    from sfjax.agent import networks as nets

    return nets.Encoder(
        tuple(model.conv_features),
        tuple(model.conv_kernels),
        tuple(model.conv_strides),
        model.conv_padding,
        model.feature_dim,
        model.phi_relu,
        model.depth_scale,
        normalize=getattr(model, "phi_norm", False),
        dtype=model.dtype,
        param_dtype=model.param_dtype,
        conv_impl=model.conv_impl,
    )


def feature_fn(model) -> Callable:
    """jitted ``f(phi_params, obs [B, ...]) -> φ [B, d] float32``."""
    import jax
    import jax.numpy as jnp

    enc = encoder_of(model)
    return jax.jit(lambda p, obs: enc.apply({"params": p}, obs).astype(jnp.float32))


# ---- trajectories -----------------------------------------------------------------------------


def default_max_steps(env) -> int:
    """Twice the longest optimal episode from any start state plus 10, at most the step limit."""
    from sfjax.mazes import astar

    ctg = astar.bfs_cost_to_go(env.layout)[env.layout.starts]
    worst = int(ctg[ctg < astar.UNREACHABLE].max()) if np.any(ctg < astar.UNREACHABLE) else env.step_limit
    return int(min(env.step_limit, 2 * worst + 10))


def astar_episodes_fn(env, num_episodes: int, max_steps: int) -> Callable:
    """jitted ``f(rng) -> (obs [T+1, E, ...], pose [T+1, E, 3], valid [T+1, E], success [T+1, E])``:
    ``num_episodes`` A* episodes from random starts; state t of an episode is valid while no
    earlier state was done (so the goal state is the last valid one)."""
    import jax
    import jax.numpy as jnp

    from sfjax.mazes import rollout

    policy = rollout.astar_policy(env)

    def run(rng):
        k_reset, k_act = jax.random.split(rng)
        s = jax.vmap(env.reset)(jax.random.split(k_reset, num_episodes))

        def body(carry, key):
            s, valid = carry
            rec = (s.obs, s.info["pose"], valid, s.info["success"])
            a = jax.vmap(policy)(s, jax.random.split(key, num_episodes))
            return (jax.vmap(env.step)(s, a), valid & ~s.done), rec

        _, out = jax.lax.scan(body, (s, jnp.ones(num_episodes, bool)), jax.random.split(k_act, max_steps + 1))
        return out

    return jax.jit(run)


def collect(env, rng, episodes: int, max_steps: int, on_obs: Callable, batch: int = 64) -> dict:
    """A* episodes in batches; ``on_obs(obs [N, ...]) -> dict of arrays [N, ...]`` (features) is
    applied to each batch's valid samples, the observations are not kept.

    Returns numpy arrays over samples: ``pose`` [N, 3], ``episode`` [N], ``step`` [N],
    ``terminal`` [N] (a goal state), the ``on_obs`` outputs, and per episode ``success`` [E],
    ``length`` [E] (actions taken: valid samples - 1)."""
    import jax

    b = max(1, min(batch, episodes))
    fn = astar_episodes_fn(env, b, max_steps)
    parts: dict[str, list] = {}
    succ, length = [], []
    for i in range(-(-episodes // b)):
        obs, pose, valid, success = jax.device_get(fn(jax.random.fold_in(rng, i)))
        n = min(b, episodes - i * b)
        obs, pose, valid, success = obs[:, :n], pose[:, :n], valid[:, :n], success[:, :n]
        t_idx, e_idx = np.nonzero(valid)  # time-major; reorder episode-major
        order = np.lexsort((t_idx, e_idx))
        t_idx, e_idx = t_idx[order], e_idx[order]
        feats = on_obs(obs[t_idx, e_idx])
        for key, v in dict(
            pose=pose[t_idx, e_idx], episode=e_idx + i * b, step=t_idx, terminal=success[t_idx, e_idx], **feats
        ).items():
            parts.setdefault(key, []).append(np.asarray(v))
        succ.append((valid & success).any(0))
        length.append(valid.sum(0) - 1)
    out = {key: np.concatenate(v) for key, v in parts.items()}
    out["success"], out["length"] = np.concatenate(succ), np.concatenate(length)
    return out


def split_episodes(num_episodes: int, heldout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train episode ids, held-out episode ids), a random split with at least one of each."""
    if num_episodes < 2:
        raise PoseError(f"--episodes {num_episodes}: need at least 2 episodes (one to train on, one held out)")
    n_out = min(num_episodes - 1, max(1, int(round(heldout * num_episodes))))
    perm = np.random.default_rng(seed).permutation(num_episodes)
    return np.sort(perm[n_out:]), np.sort(perm[:n_out])


# ---- the regressor ----------------------------------------------------------------------------


def pose_targets(pose: np.ndarray) -> np.ndarray:
    """(x, y, cos yaw, sin yaw) [N, 4] from poses [N, 3]."""
    pose = np.asarray(pose, np.float64)
    return np.stack([pose[:, 0], pose[:, 1], np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    hidden: tuple = (128, 128)
    steps: int = 3000
    lr: float = 1e-3
    batch: int = 512  # minibatch size; the full set when it has fewer samples
    seed: int = 0


def _mlp_module(hidden: Sequence[int], out: int):
    import flax.linen as nn

    class PoseMLP(nn.Module):
        @nn.compact
        def __call__(self, x):
            for h in hidden:
                x = nn.relu(nn.Dense(h)(x))
            return nn.Dense(out)(x)

    return PoseMLP()


def fit_mlp(x: np.ndarray, y: np.ndarray, cfg: MLPConfig = MLPConfig()) -> tuple[Callable, dict]:
    """Fit ``y ≈ MLP(x)`` (targets [N, 4] = x, y, cos, sin): inputs standardised with the training
    mean / std (constant inputs get std 1), x and y standardised, MSE, Adam.

    Returns (``predict(x) -> [M, 4]`` numpy, info with the final training loss)."""
    import jax
    import jax.numpy as jnp
    import optax

    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y) or len(x) == 0:
        raise ValueError(f"fit_mlp: x {x.shape}, y {y.shape}: expected [N, d] and [N, k] with N > 0")
    x_mu, x_sd = x.mean(0), x.std(0)
    x_sd = np.where(x_sd > 1e-6 * max(1.0, float(np.abs(x).max())), x_sd, 1.0).astype(np.float32)
    y_mu, y_sd = np.zeros(y.shape[1], np.float32), np.ones(y.shape[1], np.float32)
    y_mu[:2], y_sd[:2] = y[:, :2].mean(0), np.maximum(y[:, :2].std(0), 1e-3)
    xs, ys = jnp.asarray((x - x_mu) / x_sd), jnp.asarray((y - y_mu) / y_sd)
    model = _mlp_module(tuple(cfg.hidden), y.shape[1])
    k_init, k_batch = jax.random.split(jax.random.PRNGKey(cfg.seed))
    params = model.init(k_init, xs[:1])["params"]
    opt = optax.adam(cfg.lr)
    n, bsz = len(x), min(cfg.batch, len(x))
    full = bsz == n

    def loss_fn(p, xb, yb):
        return jnp.mean(jnp.square(model.apply({"params": p}, xb) - yb))

    @jax.jit
    def train(params, key):
        def step(carry, k):
            p, s = carry
            if full:
                xb, yb = xs, ys
            else:
                idx = jax.random.randint(k, (bsz,), 0, n)
                xb, yb = xs[idx], ys[idx]
            loss, g = jax.value_and_grad(loss_fn)(p, xb, yb)
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), loss

        (p, _), losses = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, cfg.steps))
        return p, losses

    params, losses = train(params, k_batch)
    apply = jax.jit(lambda p, xb: model.apply({"params": p}, xb))
    final = float(jax.device_get(loss_fn(params, xs, ys)))

    def predict(xq):
        xq = (np.asarray(xq, np.float32) - x_mu) / x_sd
        return np.asarray(apply(params, jnp.asarray(xq))) * y_sd + y_mu

    losses = np.asarray(losses)
    return predict, dict(train_loss=final, last_minibatch_loss=float(losses[-1]) if len(losses) else None)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def pred_yaw(pred: np.ndarray) -> np.ndarray:
    return np.arctan2(pred[:, 3], pred[:, 2])


def errors(pred: np.ndarray, pose: np.ndarray) -> dict:
    """Position (m) and heading (degrees) errors of predictions [N, 4] against poses [N, 3]."""
    pos = np.linalg.norm(np.asarray(pred[:, :2], np.float64) - pose[:, :2], axis=-1)
    head = np.degrees(np.abs(_wrap(pred_yaw(pred) - pose[:, 2])))
    return dict(
        position_rmse_m=float(np.sqrt(np.mean(pos**2))),
        position_median_m=float(np.median(pos)),
        position_mean_m=float(np.mean(pos)),
        heading_median_deg=float(np.median(head)),
        heading_mean_deg=float(np.mean(head)),
        samples=int(len(pose)),
    )


def mean_pose_prediction(train_pose: np.ndarray, n: int) -> np.ndarray:
    """The control: the mean training position and the circular-mean training heading, n times."""
    t = pose_targets(train_pose)
    yaw = math.atan2(float(t[:, 3].mean()), float(t[:, 2].mean()))
    row = np.array([t[:, 0].mean(), t[:, 1].mean(), math.cos(yaw), math.sin(yaw)], np.float32)
    return np.broadcast_to(row, (n, 4)).copy()


def regress(
    feats: np.ndarray, pose: np.ndarray, train_idx: np.ndarray, test_idx: np.ndarray, cfg: MLPConfig = MLPConfig()
) -> dict:
    """Fit on ``train_idx`` samples, report train and held-out errors and the held-out predictions."""
    t0 = time.perf_counter()
    predict, info = fit_mlp(feats[train_idx], pose_targets(pose[train_idx]), cfg)
    p_train, p_test = predict(feats[train_idx]), predict(feats[test_idx])
    return dict(
        heldout=errors(p_test, pose[test_idx]),
        train=errors(p_train, pose[train_idx]),
        fit=dict(info, wall_s=round(time.perf_counter() - t0, 2)),
        pred=p_test,
    )


# ---- the picture ------------------------------------------------------------------------------


def _draw_maze(ax, layout):
    from sfjax.mazes.world import OBJECT_COLORS

    H, W = layout.shape
    img = np.ones((H, W, 3))
    img[layout.walls] = 0.3
    for r, c, ch in layout.objects:  # objects pale, so that they do not look like the markers
        img[r, c] = 0.55 + 0.45 * np.asarray(OBJECT_COLORS[ch])
    img[layout.goal] = (0.7, 0.95, 0.7)
    ax.imshow(img, extent=(0, W, 0, H), origin="upper", interpolation="nearest", zorder=0)
    gx, gy = layout.cell_center(*layout.goal)
    ax.text(gx, gy, "G", ha="center", va="center", fontsize=14, color="green", alpha=0.6, zorder=1)
    for r, c, ch in layout.objects:
        x, y = layout.cell_center(r, c)
        ax.text(x, y, ch, ha="center", va="center", fontsize=9, color="0.3", zorder=1)
    ax.set_xlim(0, W)
    ax.set_ylim(0, H)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _draw_poses(ax, pose, pred, title):
    import matplotlib.collections as mc

    segs = np.stack([pose[:, :2], pred[:, :2]], 1)
    ax.add_collection(mc.LineCollection(segs, colors="0.35", linewidths=0.6, alpha=0.5, zorder=2))
    L = 0.25
    yaw_p = pred_yaw(pred)
    ax.quiver(
        pose[:, 0],
        pose[:, 1],
        np.cos(pose[:, 2]) * L,
        np.sin(pose[:, 2]) * L,
        angles="xy",
        scale_units="xy",
        scale=1,
        color="goldenrod",
        width=0.004,
        zorder=3,
    )
    ax.scatter(pose[:, 0], pose[:, 1], s=22, c="gold", edgecolors="k", linewidths=0.4, zorder=4, label="true")
    ax.quiver(
        pred[:, 0],
        pred[:, 1],
        np.cos(yaw_p) * L,
        np.sin(yaw_p) * L,
        angles="xy",
        scale_units="xy",
        scale=1,
        color="royalblue",
        width=0.004,
        zorder=3,
    )
    ax.scatter(pred[:, 0], pred[:, 1], s=14, c="royalblue", edgecolors="none", zorder=5, label="predicted")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)


def _shown(episode: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    """Sample indices of whole episodes, in random order, until about ``max_points`` samples."""
    eps = np.random.default_rng(seed).permutation(np.unique(episode))
    keep, n = [], 0
    for e in eps:
        m = int(np.sum(episode == e))
        if keep and n + m > max_points:
            break
        keep.append(e)
        n += m
    return np.nonzero(np.isin(episode, keep))[0]


def plot(
    path: str,
    layout,
    pose: np.ndarray,
    preds: dict,
    titles: dict,
    suptitle: str = "",
    episode: np.ndarray | None = None,
    max_points: int = 200,
    seed: int = 0,
) -> str:
    """pose.png: the maze with true vs predicted held-out positions for each entry of ``preds``
    ({'phi': [N, 4], 'random_phi': [N, 4]}; whole episodes, about ``max_points`` samples, their true
    paths dotted), and predicted vs true yaw of all held-out samples."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    episode = np.zeros(len(pose), int) if episode is None else np.asarray(episode)
    idx = _shown(episode, max_points, seed)
    names = list(preds)
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(5.2 * (len(names) + 1), 5.0))
    for ax, name in zip(axes, names):
        _draw_maze(ax, layout)
        for e in np.unique(episode[idx]):
            sel = idx[episode[idx] == e]
            ax.plot(pose[sel, 0], pose[sel, 1], ":", color="darkgoldenrod", lw=0.8, zorder=2)
        _draw_poses(ax, pose[idx], preds[name][idx], titles.get(name, name))
        ax.text(
            0.01,
            0.01,
            f"{len(idx)} of {len(pose)} held-out samples ({len(np.unique(episode[idx]))} episodes)",
            transform=ax.transAxes,
            fontsize=7,
            color="w",
            va="bottom",
        )
    ax = axes[-1]
    true_deg = np.degrees(_wrap(pose[:, 2]))
    colors = {"phi": "royalblue", "random_phi": "0.55"}
    for name in reversed(names):  # the learned φ on top
        err = _wrap(pred_yaw(preds[name]) - pose[:, 2])
        ax.scatter(
            true_deg,
            true_deg + np.degrees(err),
            s=8,
            alpha=0.5,
            color=colors.get(name),
            edgecolors="none",
            label=titles.get(name, name).split("\n")[0],
        )
    ax.plot([-180, 180], [-180, 180], "k--", lw=0.8)
    ax.set_xlim(-200, 200)
    ax.set_ylim(-380, 380)
    ax.set_xlabel("true yaw (deg)")
    ax.set_ylabel("predicted yaw (deg, unwrapped to within 180 of the true)")
    ax.set_title("heading of held-out samples", fontsize=9)
    ax.legend(loc="upper left", fontsize=7)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    media.save_png(fig, path, dpi=110)
    plt.close(fig)
    return path


# ---- the analysis -----------------------------------------------------------------------------


def default_seed(run) -> int:
    """A data seed that is no training seed and not the test seed."""
    return max(run.test_seed, run.seed + run.num_seeds - 1) + 1


def analyse(
    loaded: LoadedRun,
    map_name: str | None = None,
    episodes: int = 400,
    seed: int | None = None,
    heldout: float = 0.2,
    max_steps: int | None = None,
    mlp: MLPConfig = MLPConfig(),
    out: str | None = None,
    command: str | None = None,
    batch: int = 64,
) -> dict:
    """The whole analysis of one loaded stage; writes pose.json and pose.png into ``out``."""
    import jax

    from sfjax.cli.loop import make_env

    t_start = time.perf_counter()
    s, k, st = loaded.setup, loaded.k, loaded.stage
    run = s.run
    train_seeds = list(range(run.seed, run.seed + run.num_seeds))
    seed = default_seed(run) if seed is None else int(seed)
    if seed in train_seeds or seed == run.test_seed:
        raise PoseError(
            f"--seed {seed}: the run trains with seed(s) {train_seeds} and tests with run.test_seed="
            f"{run.test_seed}; choose another (default {default_seed(run)})"
        )
    if not 0.0 < heldout < 1.0:
        raise PoseError(f"--heldout {heldout}: expected a fraction in (0, 1)")
    if map_name is None:
        env, source = st.env, s.sources[k]
    else:
        from sfjax.mazes import layout as layout_lib

        try:
            layout_lib.load(map_name)
        except (OSError, ValueError) as e:
            raise PoseError(f"--map {map_name}: {e} (registered maps: {', '.join(layout_lib.registered())})") from None
        source = map_name if map_name.lower() in layout_lib.registered() else os.path.abspath(map_name)
        env = make_env(source, s.env_overrides[k])
        if tuple(env.observation_shape) != tuple(st.env.observation_shape) or env.obs_dtype != st.env.obs_dtype:
            raise PoseError(
                f"--map {map_name}: observations {env.observation_shape} {env.obs_dtype}, the network "
                f"takes {st.env.observation_shape} {st.env.obs_dtype}"
            )
    max_steps = default_max_steps(env) if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise PoseError(f"--max-steps {max_steps}: expected >= 1")

    # the learned φ and the control φ of a fresh network (the trainer's own init)
    phi_fn = feature_fn(st.model)
    p_phi = loaded.params["phi"]
    dummy = jax.numpy.zeros((1,) + tuple(st.obs_shape), st.obs_dtype)
    p_rand = st.learner.init_params(jax.random.fold_in(jax.random.PRNGKey(seed), 1), dummy)["phi"]
    fb = 1024

    def on_obs(obs):
        f, r = [], []
        for i in range(0, len(obs), fb):
            o = jax.numpy.asarray(obs[i : i + fb])
            f.append(np.asarray(phi_fn(p_phi, o)))
            r.append(np.asarray(phi_fn(p_rand, o)))
        return dict(phi=np.concatenate(f), random_phi=np.concatenate(r))

    t0 = time.perf_counter()
    data = collect(env, jax.random.PRNGKey(seed), episodes, max_steps, on_obs, batch=batch)
    t_collect = time.perf_counter() - t0
    ep_train, ep_test = split_episodes(episodes, heldout, seed)
    tr = np.nonzero(np.isin(data["episode"], ep_train))[0]
    te = np.nonzero(np.isin(data["episode"], ep_test))[0]
    pose = data["pose"].astype(np.float64)

    results, preds = {}, {}
    for name in ("phi", "random_phi"):
        r = regress(data[name], pose, tr, te, mlp)
        preds[name] = r.pop("pred")
        results[name] = r
        results[name]["feature_std_mean"] = float(np.mean(np.std(data[name][tr], 0)))
        results[name]["dead_features"] = int(np.sum(np.std(data[name][tr], 0) <= 1e-6))
    mp_test = mean_pose_prediction(pose[tr], len(te))
    results["mean_pose"] = dict(
        heldout=errors(mp_test, pose[te]), train=errors(mean_pose_prediction(pose[tr], len(tr)), pose[tr])
    )

    from sfjax.mazes import astar

    lat = np.stack([np.asarray(a) for a in astar.pose_to_state(env.layout, pose.astype(np.float32))], -1)
    seen = {tuple(x) for x in lat[tr]}
    lattice_seen = float(np.mean([tuple(x) in seen for x in lat[te]])) if len(te) else None

    H, W = env.layout.shape
    meta = loaded.meta
    report = dict(
        command=command,
        run_dir=loaded.run_dir,
        task=s.task.name,
        method=s.method,
        kind=s.agent.kind,
        transfer=s.agent.transfer,
        stage=k,
        stage_map=s.maps[k],
        map=env.layout.name,
        map_source=source,
        map_shape=[H, W],
        checkpoint=dict(
            position=loaded.position,
            restore=loaded.restore,
            **{
                key: meta.get(key)
                for key in ("env_steps", "steps_before", "updates", "stage_done", "finished", "chunk")
            },
        ),
        run_seed=run.seed,
        num_seeds=run.num_seeds,
        seed_index=loaded.seed_index,
        trained_seed=run.seed + loaded.seed_index,
        features=dict(
            module="params['phi'] (networks.Encoder)",
            dim=int(data["phi"].shape[1]),
            relu=bool(st.model.phi_relu),
            dtype=str(np.dtype(st.model.dtype)),
        ),
        data=dict(
            seed=seed,
            policy="astar (rollout.astar_policy, true pose)",
            episodes=episodes,
            train_episodes=int(len(ep_train)),
            heldout_episodes=int(len(ep_test)),
            heldout_fraction=heldout,
            max_steps=max_steps,
            samples=int(len(pose)),
            train_samples=int(len(tr)),
            heldout_samples=int(len(te)),
            episodes_reaching_goal=int(np.sum(data["success"])),
            episode_length_mean=float(np.mean(data["length"])),
            heldout_lattice_seen=lattice_seen,
            collect_wall_s=round(t_collect, 2),
        ),
        mlp=dict(
            hidden=list(mlp.hidden),
            activation="relu",
            optimizer="adam",
            lr=mlp.lr,
            steps=mlp.steps,
            batch=mlp.batch,
            seed=mlp.seed,
            targets=list(TARGETS),
            standardise="inputs (train mean/std); x, y targets (train mean/std)",
            loss="mse",
        ),
        results=results,
        heldout=dict(
            position_rmse_m=results["phi"]["heldout"]["position_rmse_m"],
            position_median_m=results["phi"]["heldout"]["position_median_m"],
            heading_median_deg=results["phi"]["heldout"]["heading_median_deg"],
        ),
        device=str(jax.devices()[0]),
        jax=jax.__version__,
    )
    out = loaded.run_dir if out is None else os.path.abspath(out)
    os.makedirs(out, exist_ok=True)
    titles = {}
    for name, label in (
        ("phi", f"learned φ ({s.method}, stage {k}, env step {meta.get('env_steps')})"),
        ("random_phi", "random-init φ (control)"),
    ):
        h = results[name]["heldout"]
        titles[name] = (
            f"{label}\nheld-out: pos RMSE {h['position_rmse_m']:.2f} m, median {h['position_median_m']:.2f} m,"
            f" heading median {h['heading_median_deg']:.0f}°"
        )
    mh = results["mean_pose"]["heldout"]
    sup = (
        f"{s.task.name} / {env.layout.name}: MLP(128,128) pose regression from φ, {len(te)} held-out samples of "
        f"{len(ep_test)} A* episodes (mean-pose control: RMSE {mh['position_rmse_m']:.2f} m, heading median "
        f"{mh['heading_median_deg']:.0f}°)"
    )
    png = plot(
        os.path.join(out, OUT_PNG), env.layout, pose[te], preds, titles, sup, episode=data["episode"][te], seed=seed
    )
    report["png"] = png
    report["wall_s"] = round(time.perf_counter() - t_start, 2)
    path = os.path.join(out, OUT_JSON)
    with open(path + ".tmp", "w") as f:
        json.dump(_jsonable(report), f, indent=2, allow_nan=True)
    os.replace(path + ".tmp", path)
    report["json"] = path
    return report


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


# ---- CLI --------------------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sfjax.pose",
        description="Regress the true pose from the learned features φ along A* trajectories "
        "(the paper's Fig. 7 analysis); writes pose.json and pose.png.",
    )
    p.add_argument("run_dir", help="a run directory of python -m sfjax.train (config.yaml, checkpoints/)")
    p.add_argument("--stage", type=int, default=None, help="stage index (default: that of the latest checkpoint)")
    p.add_argument("--map", default=None, help="map to collect trajectories on (default: the stage's own)")
    p.add_argument("--episodes", type=int, default=400, help="A* episodes (default 400)")
    p.add_argument("--heldout", type=float, default=0.2, help="fraction of episodes held out (default 0.2)")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="data seed: starts, split, control init (default: max(test_seed, last training seed) + 1)",
    )
    p.add_argument(
        "--seed-index", type=int, default=0, help="which vmapped seed of a run.num_seeds > 1 run (default 0)"
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="steps per episode (default: 2 x the longest optimal episode + 10, at most the step limit)",
    )
    p.add_argument("--mlp-steps", type=int, default=MLPConfig.steps)
    p.add_argument("--mlp-lr", type=float, default=MLPConfig.lr)
    p.add_argument("--mlp-batch", type=int, default=MLPConfig.batch)
    p.add_argument(
        "--restore",
        choices=("full", "params"),
        default="full",
        help="full: the TrainState as resume restores it (default); params: params alone (less memory)",
    )
    p.add_argument("--out", default=None, help="output directory (default: the run dir)")
    return p


def main(argv: Sequence[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    command = "python -m sfjax.pose " + " ".join(shlex.quote(a) for a in argv)
    try:
        if args.episodes < 2:
            raise PoseError(f"--episodes {args.episodes}: need at least 2")
        if args.mlp_steps < 1 or args.mlp_batch < 1 or args.mlp_lr <= 0:
            raise PoseError("--mlp-steps, --mlp-batch and --mlp-lr must be positive")
        loaded = load_run(args.run_dir, args.stage, args.seed_index, args.restore)
        rep = analyse(
            loaded,
            args.map,
            args.episodes,
            args.seed,
            args.heldout,
            args.max_steps,
            MLPConfig(steps=args.mlp_steps, lr=args.mlp_lr, batch=args.mlp_batch),
            args.out,
            command,
        )
    except PoseError as e:
        print(f"sfjax.pose: error: {e}", file=sys.stderr)
        sys.exit(2)
    r = rep["results"]
    print(
        f"{rep['task']} {rep['method']} stage {rep['stage']} ({rep['stage_map']}) on {rep['map']}, checkpoint "
        f"{rep['checkpoint']['position']} (env step {rep['checkpoint']['env_steps']}); "
        f"{rep['data']['train_samples']} train / {rep['data']['heldout_samples']} held-out samples"
    )
    print(f"{'held-out':14s} {'pos RMSE m':>10s} {'pos med m':>10s} {'head med deg':>13s}")
    for name in ("phi", "random_phi", "mean_pose"):
        h = r[name]["heldout"]
        print(f"{name:14s} {h['position_rmse_m']:10.3f} {h['position_median_m']:10.3f} {h['heading_median_deg']:13.1f}")
    print(f"wrote {rep['json']} and {rep['png']}")
    return rep


if __name__ == "__main__":
    main()
