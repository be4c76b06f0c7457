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


HLO_CAST = """HloModule m

%body (p: (s32[], f32[64,32])) -> (s32[], f32[64,32]) {
  %p = (s32[], f32[64,32]{1,0}) parameter(0)
  %w = f32[64,32]{1,0} get-tuple-element(%p), index=1
  %i = s32[] get-tuple-element(%p), index=0
  %cast = bf16[32,64]{1,0} fusion(%w), kind=kLoop, calls=%fused_transpose
  %other = bf16[64,32]{1,0} fusion(%cast), kind=kLoop, calls=%fused_transpose.1
  %use = f32[64,32]{1,0} fusion(%other, %w), kind=kLoop, calls=%fused_add
  ROOT %t = (s32[], f32[64,32]{1,0}) tuple(%i, %use)
}

ENTRY %main (a: (s32[], f32[64,32])) -> (s32[], f32[64,32]) {
  %a = (s32[], f32[64,32]{1,0}) parameter(0)
  ROOT %while = (s32[], f32[64,32]{1,0}) while(%a), condition=%cond, body=%body
}
"""


def test_traffic_flags_casts_of_the_carried_weights():
  """A fusion that reads only the loop's carry and writes bf16 (a weight's convert or re-layout
  for its GEMM) is a carry cast; one that reads another op's result, or writes f32, is not."""
  rows = {r["name"]: r for r in aot.traffic(HLO_CAST)}
  assert rows["cast"]["casts_carry"] and rows["cast"]["bytes"] == 64 * 32 * (4 + 2)
  assert rows["cast"]["written"] == 64 * 32 * 2
  assert not rows["other"]["casts_carry"]  # its operand is not carried
  assert not rows["use"]["casts_carry"]  # writes f32
