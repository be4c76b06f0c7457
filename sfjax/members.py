"""The members of one training program: hyperparameter points x seeds, vmapped together.

``python -m sfjax.train task=map3 agent=sf_rl sweep.agent.lr=[1e-5,2.5e-5,5e-5] run.num_seeds=4`` trains
3 x 4 = 12 members in one compiled program: every TrainState leaf has a leading member axis, and
member ``m`` is point ``m // num_seeds`` (the grid product of the ``sweep.agent`` lists, in the order
of ``MEMBER_KEYS``, the first key varying slowest) with seed ``run.seed + m % num_seeds``. Member m
gets the PRNG keys a ``seed=<its seed> run.num_seeds=1`` run makes and its point's values in
``TrainState.hp`` (sfjax.agent.trainer), so it is that one-member run, up to vmap's rounding.

Only the numbers the compiled update reads from ``TrainState.hp`` may differ between members: the
explicit ``MEMBER_KEYS`` (``member_keys(agent)`` of an agent kind: those its learner reads). Every
other setting (shapes, network widths, batch size, replay capacity, counts such as
``learning_starts`` / ``update_every`` / ``target_update_every`` that are static in the program)
is one per program; sweep those with Hydra's ``-m`` (one program per job). Pure Python: the CLI's
checks, the report and the trainer share it.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Mapping, Sequence

# agent.<key> values the update reads per member: TrainState.hp's keys (trainer.HP_KEYS is this list).
MEMBER_KEYS = (
    "lr",
    "gamma",
    "eps_start",
    "eps_end",
    "eps_decay_steps",
    "eps_eval",
    "recon_weight",
    "b_weight",
    "huber_delta",
)
# Which of them each learner reads (sfjax/agent/update.py, acting.py): SF-RL's huber_delta is a
# static number of its Q term, DQN has no reconstruction nor B, the supervised learner does not act
# while it trains (only its tests read eps_eval).
_EPS = ("eps_start", "eps_end", "eps_decay_steps", "eps_eval")
_READ = {
    "sf_rl": ("lr", "gamma", *_EPS, "recon_weight", "b_weight"),
    "dqn": ("lr", "gamma", *_EPS, "huber_delta"),
    "supervised": ("lr", "eps_eval"),
}


def member_keys(kind: str) -> tuple[str, ...]:
    """The ``agent`` keys that may differ between the members of agent ``kind``'s program."""
    return _READ.get(kind, ())


@dataclasses.dataclass(frozen=True)
class Member:
    index: int
    seed: int
    hparams: Mapping[str, float]  # {"agent.lr": 1e-5, ...}: the point's values ({} without a sweep)


def points(sweep_agent: Mapping[str, Sequence[float] | None]) -> list[dict]:
    """The grid product of ``sweep.agent``'s lists as [{"agent.<key>": value}], in ``MEMBER_KEYS``
    order (the first key slowest); [{}] without a sweep."""
    keys = [k for k in MEMBER_KEYS if sweep_agent.get(k) is not None]
    return [
        {f"agent.{k}": v for k, v in zip(keys, vals)} for vals in itertools.product(*(sweep_agent[k] for k in keys))
    ]


def expand(sweep_agent: Mapping[str, Sequence[float] | None], seed: int, num_seeds: int) -> tuple[Member, ...]:
    """Every member: points (slowest) x seeds."""
    return tuple(
        Member(index=p * num_seeds + s, seed=seed + s, hparams=point)
        for p, point in enumerate(points(sweep_agent))
        for s in range(num_seeds)
    )


def label(hparams: Mapping[str, float] | None) -> str:
    """``agent.lr=1e-05,agent.gamma=0.9``: a point's name in tables ('' without a sweep)."""
    return ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in (hparams or {}).items())
