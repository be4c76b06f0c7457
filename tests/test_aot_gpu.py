"""scripts/aot_gpu.py's byte count of a compiled loop body (the GPU compile itself needs the CUDA
plugin, not in CI; this checks the counting on a CPU compile of the same HLO text format)."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp

_spec = importlib.util.spec_from_file_location(
    "aot_gpu", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "aot_gpu.py")
aot = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(aot)


def test_nbytes_of_shapes_and_tuples():
  assert aot._nbytes("f32[16,2,512]{2,1,0}") == 16 * 2 * 512 * 4
  assert aot._nbytes("(bf16[3,4]{1,0}, u8[10]{0}, pred[])") == 3 * 4 * 2 + 10 + 1


def test_traffic_counts_the_loop_body_and_only_what_is_gathered():
  """An elementwise step of 1,000 f32 per iteration and a 1 KB row sliced from a 4 MB table:
  the table must count as the row it gives, not 4 MB."""
  def f(x, table, i):
    def body(j, c):
      x, acc = c
      return x * 1.5 + 1.0, acc + jax.lax.dynamic_slice(table, (i + j, 0), (1, 256))[0]
    return jax.lax.fori_loop(0, 3, body, (x, jnp.zeros(256)))

  txt = jax.jit(f).lower(jnp.ones(1000), jnp.ones((4096, 256)), 0).compile().as_text()
  rows = aot.traffic(txt)
  total = sum(r["bytes"] for r in rows)
  assert rows and all(r["bytes"] >= 0 for r in rows)
  assert total >= 2 * 1000 * 4  # x read and written each iteration
  assert total < 4096 * 256 * 4 // 4  # nowhere near the whole table
