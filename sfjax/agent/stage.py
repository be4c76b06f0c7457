"""What the training loop (sfjax/cli/loop.py) calls on a stage: ``Stage``, and the optional parts a
stage may have, each a protocol the loop checks with ``isinstance`` (sfjax.agent.trainer.Stage has
them all; a test's fake stage may have only ``Stage``'s)."""

from __future__ import annotations

from typing import Any, Mapping, Optional, Protocol, Sequence, runtime_checkable


@runtime_checkable
class Stage(Protocol):
    """One stage (one map) of a task; ``make_stage(agent, net, run, env, k, old_envs)`` builds it."""

    def init(self, rng, prev=None) -> Any:
        """Stage k's TrainState (a pytree); ``prev``: stage k-1's final one, or None."""

    def run_chunk(self, ts) -> tuple[Any, Mapping]:
        """run.chunk_steps env steps (and their updates): the new TrainState and a dict of scalars."""

    def env_steps(self, ts) -> int:
        """Env steps this stage has taken."""

    def evaluate(self, ts, rng, task: int) -> Mapping:
        """The periodic test on task i <= k."""

    def final_test(self, ts, task: int) -> Any:
        """The Table 1 test of a task: one summary dict, or one per vmapped seed."""


@runtime_checkable
class AbstractState(Protocol):
    def abstract_state(self) -> Any:
        """The TrainState's shapes (no buffers): memory check, restore template, compile ahead."""


@runtime_checkable
class CompileJobs(Protocol):
    def compile_jobs(self, ts, tasks: Optional[Sequence[int]] = None) -> dict:
        """{part: [zero-argument compile job]} for 'eval', 'chunk' and 'final' programs."""


@runtime_checkable
class OldTaskEqs(Protocol):
    def old_task_eqs(self, task: int) -> tuple:
        """The test-time equations of an old task, the configured one first (() for none);
        ``final_test(ts, task, eq=eq)`` tests with another."""


@runtime_checkable
class TestEpsilon(Protocol):
    def with_test_eps(self, ts, eps: float) -> Any:
        """``ts`` whose tests act ε-greedy at ``eps`` (run.final_test_eps), the same programs."""


@runtime_checkable
class WeightCopy(Protocol):
    """A stage that keeps a working copy of the weights, and can restore a checkpoint without one."""

    learner: Any  # learner.copy_dtype: the copy's dtype, None when there is no copy

    def abstract_state_without_copy(self) -> Any: ...
