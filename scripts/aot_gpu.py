"""Compile for an H100 on a machine with no GPU: the Pallas kernels of network.conv_impl=implicit
(Triton -> PTX -> cubin) and the whole K-seed SF update, with the kernels XLA would launch.

  python scripts/aot_gpu.py [--seeds 16] [--batch 64] [--blocks 64x128,128x128]
      [--update-variants matmul,implicit] [--top 8] [--out FILE.json]

Deviceless ahead-of-time compilation (jax.experimental.topologies with an XLA GPU target config):
XLA runs its whole GPU pipeline, Triton's compile of every ``pallas_call`` and ptxas included, for
the device the config describes (``--target-config``, default an H100 SXM: sm_90, 132 SMs, 228 KiB
of shared memory a block). What it shows, before any GPU time is spent: that each kernel compiles
for sm_90 at each tile size, its launch (grid, 128-thread programs, shared memory), and the update's
kernel sequence, and the bytes each of its ops reads and writes, for conv_impl=matmul and =implicit
(``--update-variants``; the update in a loop as `python -m sfjax.bench train` times it, so its carry
is updated in place), summed by what each op does (a fusion's root: pad, select, transpose, ...;
gemm; pallas) and by the network part and pass it belongs to ('decoder/up_3 bwd', 'outside the
network': the optimiser, the replay, the losses), and apart the casts of its carried weights to bf16
(their converts and re-layouts: what ``agent.weight_copy``, the default, removes; a variant ending in
``+cast`` compiles the update without it; ``+mu16`` with ``agent.adam_mu_dtype=bfloat16``). The update is
memory-bound at 16 seeds, so those bytes are the first thing a change to it must lower. What it
cannot show: any time. XLA cannot autotune without the device either, so its GEMM choices here are
its defaults, not the GPU's.

Needs jax with the CUDA plugin of the GPU machine's version (there: jax 0.11.2 with CUDA 13, which
wants Python 3.12); on a CPU machine, for example:

  python3.12 -m venv /tmp/vcuda && /tmp/vcuda/bin/pip install "jax[cuda13]==0.11.2" flax optax chex \
      mujoco mujoco-mjx && /tmp/vcuda/bin/python scripts/aot_gpu.py

(the plugin's check for an installed CUDA driver is skipped: JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1).
Exits 1 where a compile fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import re
import sys
import tempfile
import time

os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")  # no driver here, by design
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

# XLA's spec of an H100 SXM (xla/tools/hlo_opt/gpu_specs), runtime CUDA 13 as on the GPU machine.
H100 = """gpu_device_info { threads_per_block_limit: 1024 threads_per_warp: 32
  shared_memory_per_block: 49152 shared_memory_per_core: 233472 threads_per_core_limit: 2048
  core_count: 132 fpus_per_core: 128 block_dim_limit_x: 2147483647 block_dim_limit_y: 65535
  block_dim_limit_z: 65535 memory_bandwidth: 3352320000000 l2_cache_size: 52428800
  clock_rate_ghz: 1.98 device_memory_size: 84929347584 shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 } registers_per_core_limit: 65536
  registers_per_block_limit: 65536 }
platform_name: "CUDA" dnn_version_info { major: 9 minor: 10 } runtime_version { major: 13 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""
LAUNCH = re.compile(
    r"^\d+: (\w+) \[[^\]]*\] (\S+)(?: grid: \[(\d+), (\d+), (\d+)\] threads: "
    r"\[(\d+), \d+, \d+\]\s+shared_memory: (\d+) bytes)?"
)


def thunks(lowered, dump_root):
    """Compile ``lowered``; its thunk sequence as dicts (kind, name, programs, threads, smem)."""
    d = tempfile.mkdtemp(dir=dump_root)
    compiled = lowered.compile(compiler_options={"xla_dump_to": d, "xla_dump_hlo_pass_re": ""})
    out = []
    for path in glob.glob(os.path.join(d, "*thunk_sequence.txt")):
        for line in open(path, encoding="utf-8"):
            m = LAUNCH.match(line.strip())
            if m:
                kind, name, gx, gy, gz, th, sm = m.groups()
                row = dict(kind=kind, name=name)
                if gx:
                    row.update(
                        grid=[int(gx), int(gy), int(gz)],
                        programs=int(gx) * int(gy) * int(gz),
                        threads=int(th),
                        shared_memory=int(sm),
                    )
                out.append(row)
    return compiled, out


DTYPE_BYTES = {
    "pred": 1,
    "s8": 1,
    "u8": 1,
    "bf16": 2,
    "f16": 2,
    "s16": 2,
    "u16": 2,
    "f32": 4,
    "s32": 4,
    "u32": 4,
    "f64": 8,
    "s64": 8,
    "u64": 8,
}
SHAPE = re.compile(r"\b(" + "|".join(DTYPE_BYTES) + r")\[([0-9,]*)\]")
INSTR = re.compile(r"\s*(?:ROOT )?%(\S+) = (.+?) ([\w-]+)\((.*?)\)(?:, |$)")
FREE = (
    "parameter",
    "get-tuple-element",
    "tuple",
    "bitcast",
    "constant",
    "while",
    "conditional",
    "after-all",
    "partition-id",
    "replica-id",
)


def _nbytes(ty):
    total = 0
    for dt, dims in SHAPE.findall(ty):
        n = 1
        for d in dims.split(","):
            n *= int(d) if d else 1
        total += n * DTYPE_BYTES[dt]
    return total


def traffic(hlo_text):
    """Bytes each top-level op of the compiled loop's body reads and writes: its operands' and
    its result's sizes, where an operand that a fusion only gathers or slices from (the replay)
    counts as what those ops return. A static count, no time: an op served from cache, or one
    that reads an operand twice, is counted once; each kernel's work on top of it is not counted."""
    bodies = re.findall(r"while\(.*?body=%?([\w.\-]+)", hlo_text)
    comps = {m.group(1): m.start() for m in re.finditer(r"\n%?([\w.\-]+) [^\n]*\{\n", hlo_text)}

    def sliced_reads(callee):
        """{operand index: bytes} for the fused parameters used only by gathers / slices."""
        if callee not in comps:
            return {}
        i = comps[callee]
        lines = hlo_text[i : hlo_text.index("\n}\n", i)].splitlines()[1:]
        params, uses = {}, {}
        for line in lines:
            m = INSTR.match(line)
            if not m:
                continue
            name, ty, op, args = m.groups()
            if op == "parameter":
                params[name] = int(args)
                continue
            for a in [a.strip().lstrip("%") for a in args.split(",") if a.strip().startswith("%")]:
                uses.setdefault(a, []).append((op, _nbytes(ty)))
        out = {}
        for pname, idx in params.items():
            u = uses.get(pname, [])
            if u and all(op in ("gather", "dynamic-slice", "slice") for op, _ in u):
                out[idx] = sum(b for _, b in u)
        return out

    rows = []
    for body in bodies:
        i = hlo_text.index(f"\n%{body} ")
        sizes, params, carried = {}, set(), set()
        for line in hlo_text[i : hlo_text.index("\n}\n", i)].splitlines()[1:]:
            m = INSTR.match(line)
            if not m:
                continue
            name, ty, op, args = m.groups()
            sizes[name] = out = _nbytes(ty)
            operands = [a.strip().lstrip("%") for a in args.split(",") if a.strip().startswith("%")]
            if op == "parameter":
                params.add(name)
            elif op == "get-tuple-element" and operands and operands[0] in params:
                carried.add(name)  # an element of the loop's carry: the weights, the optimiser state, ...
            if op in FREE:
                continue
            if op in ("gather", "dynamic-slice", "slice"):
                reads = out
            else:
                callee = re.search(r"calls=%?([\w.\-]+)", line)
                partial = sliced_reads(callee.group(1)) if callee else {}
                reads = sum(partial.get(j, sizes.get(a, 0)) for j, a in enumerate(operands))
            kind = (
                "pallas"
                if "__gpu$xla.gpu.triton" in line
                else "gemm"
                if ("gemm" in name or "cublas" in line)
                else "copy"
                if op == "copy"
                else "fusion"
                if op == "fusion"
                else op
            )
            on = re.search(r'op_name="([^"]+)"', line)
            full = on.group(1).split("eval_jaxpr/")[-1] if on else ""
            # a cast of carried state: reads only the carry and writes bf16 (a weight's convert or
            # re-layout for its GEMM), what a bf16 working copy of the weights would change
            cast = (
                op == "fusion"
                and bool(operands)
                and all(a in carried for a in operands)
                and "bf16[" in ty
                and "f32[" not in ty
            )
            rows.append(
                dict(
                    name=name,
                    kind=kind,
                    bytes=out + reads,
                    written=out,
                    casts_carry=cast,
                    root=root_of(name, kind),
                    scope=scope_of(full),
                    op_name=full[-100:],
                )
            )
    return rows


def root_of(name, kind):
    """What an op does, from its name: a fusion's root op as XLA names the fusion (loop_pad_fusion.4
    -> pad, input_reduce_fusion -> reduce, wrapped_convert -> convert), else its kind (gemm, pallas)."""
    if kind != "fusion":
        return kind
    base = re.sub(r"\.\d+$", "", name)
    return re.sub(r"_fusion$", "", re.sub(r"^(loop|input|wrapped)_", "", base)) or base


def scope_of(op_name):
    """The network part an op belongs to and its pass, from its op_name: the Flax scope after the
    network's method ('decoder/up_3', 'phi/conv_0', 'psi') with ' bwd' where a transpose( wraps
    the method (the VJP) and ' fwd' where none does; 'outside the network' for the rest (the
    optimiser's steps, the replay's gathers, the losses), whose op_names name no module."""
    parts = op_name.split("/")
    for i, seg in enumerate(parts):
        if "SFNetwork." in seg and i + 1 < len(parts):
            scope = parts[i + 1]
            if i + 2 < len(parts) and re.fullmatch(r"(conv|up|fc|dense|head|B)(_\d+)?", parts[i + 2]):
                scope += "/" + parts[i + 2]
            return scope + (" bwd" if "transpose(" in seg else " fwd")
    return "outside the network"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--blocks", default="64x128,128x128,128x64,64x64", help="BLOCK_MxBLOCK_N tiles")
    p.add_argument("--target-config", default=None, help="an XLA GpuTargetConfig text proto (default: H100)")
    p.add_argument("--no-update", action="store_true", help="only the layers")
    p.add_argument(
        "--update-variants",
        default="matmul,implicit",
        help="comma list of CONV_IMPL[-KERNEL_LAYOUT][+cast][+mu16] for the update "
        "(+cast: agent.weight_copy=false, +mu16: agent.adam_mu_dtype=bfloat16), "
        "e.g. matmul,implicit,implicit-gemm+cast,implicit-gemm+mu16",
    )
    p.add_argument("--top", type=int, default=8, help="the update's largest ops listed")
    p.add_argument("--out", default=None)
    p.add_argument(
        "--hlo-out",
        default=None,
        help="write each update variant's compiled HLO to"
        " DIR/update_VARIANT.hlo.txt (to read an op of --top back to what it fuses)",
    )
    args = p.parse_args(argv)
    from jax.experimental import topologies
    from jax.sharding import NamedSharding, PartitionSpec

    from sfjax.kernels import conv, implicit_gemm

    cfg = open(args.target_config, encoding="utf-8").read() if args.target_config else H100
    topo = topologies.get_topology_desc(platform="cuda", target_config=cfg, topology="1x1x1")
    mesh = topologies.make_mesh(topo, (1,), ("d",))
    device = topo.devices[0].device_kind
    spec = NamedSharding(mesh, PartitionSpec())
    sds = lambda shape, dt: jax.ShapeDtypeStruct(shape, dt, sharding=spec)

    def lower(f, *a):
        with jax.sharding.use_abstract_mesh(mesh.abstract_mesh):  # Pallas reads the GPU's kind here
            return jax.jit(f).lower(*a)

    dump_root = tempfile.mkdtemp(prefix="aot_gpu_")
    K, B, report, failed = args.seeds, args.batch, dict(device=device, jax=jax.__version__), []
    tiles = [tuple(int(v) for v in t.split("x")) for t in args.blocks.split(",")]
    report["layers"] = []
    measured_tiles, implicit_gemm.LAYER_TILES = implicit_gemm.LAYER_TILES, {}  # each layer at every tile
    for name, size, cin, cout, k, s, pad, transposed in implicit_gemm.PAPER_LAYERS:
        op = conv.conv_transpose2d_implicit if transposed else conv.conv2d_implicit
        x, w = sds((K, B, size, size, cin), jnp.bfloat16), sds((K, k, k, cin, cout), jnp.bfloat16)
        loss = lambda x, w: jnp.sum(op(x, w, (s, s), pad, "pallas").astype(jnp.float32))
        for bm, bn in tiles:  # the module's tile sizes are read when a kernel is traced
            implicit_gemm.BLOCK_M, implicit_gemm.BLOCK_N = bm, bn
            row = dict(layer=name, tile=f"{bm}x{bn}")
            t = time.perf_counter()
            try:
                _, seq = thunks(lower(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1))), x, w), dump_root)
                row.update(
                    compile_s=round(time.perf_counter() - t, 1),
                    kernels=[r for r in seq if r["name"].startswith("shift_matmul")],
                    other_launches=sum(1 for r in seq if not r["name"].startswith("shift_matmul")),
                )
                desc = "  ".join(
                    f"{r['name']} {r['programs']} x{r['threads']} {r['shared_memory'] // 1024} KiB"
                    for r in row["kernels"]
                )
                print(f"{name:7s} {bm:3d}x{bn:<3d} ok  {desc}", flush=True)
            except Exception as e:  # noqa: BLE001 -- report every failure, then exit 1
                row["error"] = f"{type(e).__name__}: {e}"[:4000]
                failed.append(f"{name} {bm}x{bn}")
                print(f"{name:7s} {bm:3d}x{bn:<3d} FAILED {row['error'][:800]}", flush=True)
            report["layers"].append(row)
    # the update as the trainer runs it: tiles[0] where LAYER_TILES names no tile of its own
    implicit_gemm.BLOCK_M, implicit_gemm.BLOCK_N = tiles[0]
    implicit_gemm.LAYER_TILES = measured_tiles
    if not args.no_update:
        import sfjax
        from sfjax.agent import trainer
        from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig
        from sfjax.bench.train_bench import split_variant  # the bench's suffixes (+cast, +mu16)

        report["update"] = {}
        for variant in args.update_variants.split(","):
            base, changes = split_variant(variant)
            impl, _, layout = base.partition("-")  # implicit-gemm: network.kernel_layout=gemm
            # as `python -m sfjax.bench train`: two task slots, the update in a loop (its carry in place)
            agent = dataclasses.replace(AgentConfig(), replay_capacity=4096, max_tasks=2, **changes)
            net = dataclasses.replace(NetworkConfig(), dtype="bfloat16", conv_impl=impl, kernel_layout=layout or "hwio")
            stage = trainer.make_stage(agent, net, RunConfig(num_envs=80), sfjax.make_env("map3"), 0)
            state = jax.tree_util.tree_map(lambda a: sds((K,) + a.shape, a.dtype), stage.abstract_state())
            upd = jax.vmap(stage.learner.update)
            many = lambda ts: jax.lax.fori_loop(0, 2, lambda i, t: upd(t)[0], ts)
            t = time.perf_counter()
            try:
                compiled, seq = thunks(lower(many, state), dump_root)
                launches = [r for r in seq if "programs" in r]
                hlo = compiled.as_text()
                if args.hlo_out:
                    os.makedirs(args.hlo_out, exist_ok=True)
                    with open(os.path.join(args.hlo_out, f"update_{variant}.hlo.txt"), "w", encoding="utf-8") as f:
                        f.write(hlo)
                moved = traffic(hlo)
                by_kind = {}
                for r in moved:
                    by_kind[r["kind"]] = by_kind.get(r["kind"], 0) + r["bytes"]
                gb = sum(by_kind.values()) / 1e9
                row = dict(
                    compile_s=round(time.perf_counter() - t, 1),
                    launches=len(launches),
                    triton_kernels=len({r["name"] for r in launches if r["name"].startswith("shift_matmul")}),
                    bytes_per_update=int(gb * 1e9),
                    bytes_by_kind={k: int(v) for k, v in by_kind.items()},
                    largest=sorted(moved, key=lambda r: -r["bytes"])[: args.top],
                )
                for group in ("root", "scope"):
                    sums = {}
                    for r in moved:
                        sums[r[group]] = sums.get(r[group], 0) + r["bytes"]
                    row[f"bytes_by_{group}"] = dict(sorted(sums.items(), key=lambda kv: -kv[1]))
                casts = [r for r in moved if r["casts_carry"]]
                row["carry_casts"] = dict(
                    ops=len(casts),
                    bytes=sum(r["bytes"] for r in casts),
                    bf16_elements=sum(r["written"] for r in casts) // 2,
                    by_op={r["name"]: r["bytes"] for r in casts},
                )
                kinds = "  ".join(f"{k} {v / 1e9:.2f}" for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1]))
                print(
                    f"update  {variant:14s} ok  {len(launches)} kernel launches ({row['triton_kernels']} Pallas), "
                    f"{gb:.2f} GB a update ({kinds})",
                    flush=True,
                )
                for r in row["largest"]:
                    print(
                        f"          {r['bytes'] / 1e6:7.1f} MB  {r['kind']:7s} {r['name'][:40]:40s} {r['op_name']}",
                        flush=True,
                    )
                for group in ("root", "scope"):
                    top = list(row[f"bytes_by_{group}"].items())[:12]
                    print(f"          by {group}: " + ", ".join(f"{k} {v / 1e9:.2f}" for k, v in top), flush=True)
                cc = row["carry_casts"]
                print(
                    f"          casts of carried state to bf16 (the weights' converts and re-layouts): {cc['ops']} ops, "
                    f"{cc['bytes'] / 1e9:.2f} GB, {cc['bf16_elements'] / 1e6:.0f} M bf16 elements written",
                    flush=True,
                )
            except Exception as e:  # noqa: BLE001
                row = dict(error=f"{type(e).__name__}: {e}"[:4000])
                failed.append(f"update {variant}")
                print(f"update  {variant:14s} FAILED {row['error'][:800]}", flush=True)
            report["update"][variant] = row
    report["command"] = "python scripts/aot_gpu.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1)
    if failed:
        print(f"aot_gpu: failed to compile for {device}: {', '.join(failed)}", file=sys.stderr)
        return 1
    print(f"aot_gpu: everything compiled for {device} (jax {jax.__version__}, no GPU)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
