"""scripts/aot_gpu.py's byte count of a compiled loop body (the GPU compile itself needs the CUDA
plugin, not in CI; this checks the counting on a CPU compile of the same HLO text format)."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp

_spec = importlib.util.spec_from_file_location(
    "aot_gpu", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "aot_gpu.py"
)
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


def test_root_and_scope_of_an_op():
    """The groups the byte count is summed by: a fusion's root op from its name, the network part
    and pass from its op_name (a transpose( around the module's method is the backward pass)."""
    assert aot.root_of("loop_pad_fusion.4", "fusion") == "pad"
    assert aot.root_of("input_reduce_fusion", "fusion") == "reduce"
    assert aot.root_of("wrapped_convert.3", "fusion") == "convert"
    assert aot.root_of("loop_add_subtract_fusion.1", "fusion") == "add_subtract"
    assert aot.root_of("gemm_fusion_dot.6", "gemm") == "gemm"
    assert (
        aot.scope_of(
            "vmap(transpose(jvp(SFNetwork.decode)))/decoder/up_3/cond/branch_0_fun/shift_matmul_dw/pallas_call"
        )
        == "decoder/up_3 bwd"
    )
    assert aot.scope_of("vmap(jvp(SFNetwork.decode))/decoder/up_0/reshape") == "decoder/up_0 fwd"
    assert aot.scope_of("vmap(SFNetwork.phi)/phi/conv_0/jit(_pad)/pad") == "phi/conv_0 fwd"
    assert aot.scope_of("vmap(jvp(SFNetwork.psi))/psi/slice") == "psi fwd"
    assert aot.scope_of("vmap()/sub") == "outside the network"


HLO_SCOPES = """HloModule m

%body (p: (s32[], f32[64,32])) -> (s32[], f32[64,32]) {
  %p = (s32[], f32[64,32]{1,0}) parameter(0)
  %w = f32[64,32]{1,0} get-tuple-element(%p), index=1
  %i = s32[] get-tuple-element(%p), index=0
  %loop_pad_fusion.2 = f32[80,32]{1,0} fusion(%w), kind=kLoop, calls=%fused_pad, metadata={op_name="jit(f)/vmap(transpose(jvp(SFNetwork.decode)))/decoder/up_4/jit(_pad)/pad"}
  %loop_add_subtract_fusion = f32[64,32]{1,0} fusion(%loop_pad_fusion.2, %w), kind=kLoop, calls=%fused_sub, metadata={op_name="jit(f)/vmap()/sub"}
  ROOT %t = (s32[], f32[64,32]{1,0}) tuple(%i, %loop_add_subtract_fusion)
}

ENTRY %main (a: (s32[], f32[64,32])) -> (s32[], f32[64,32]) {
  %a = (s32[], f32[64,32]{1,0}) parameter(0)
  ROOT %while = (s32[], f32[64,32]{1,0}) while(%a), condition=%cond, body=%body
}
"""


def test_traffic_rows_carry_root_and_scope():
    rows = {r["name"]: r for r in aot.traffic(HLO_SCOPES)}
    pad, sub = rows["loop_pad_fusion.2"], rows["loop_add_subtract_fusion"]
    assert pad["root"] == "pad" and pad["scope"] == "decoder/up_4 bwd"
    assert pad["bytes"] == (80 + 64) * 32 * 4
    assert sub["root"] == "add_subtract" and sub["scope"] == "outside the network"
