"""Benchmarks and profiling: ``python -m sfjax.bench env|train|eval ...`` (``sfjax.bench.cli``).

env_bench     the env step, its physics and the renderers
train_bench   the trainer's own SF-RL update and training chunks
eval_bench    a transfer stage's periodic tests, one after another and together
profiling     a JAX profiler trace summarised per kernel (``train --profile DIR``)
records       the bench.json record format and the timing rule
"""

from sfjax.bench.cli import KERNEL_KNOBS, _literal, _net_value, main

__all__ = ["KERNEL_KNOBS", "_literal", "_net_value", "main"]
