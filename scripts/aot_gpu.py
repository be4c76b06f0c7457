"""Compile for an H100 on a machine with no GPU: the Pallas kernels of network.conv_impl=implicit
(Triton -> PTX -> cubin) and the whole K-seed SF update, with the kernels XLA would launch.

  python scripts/aot_gpu.py [--seeds 16] [--batch 64] [--blocks 64x128,128x128] [--out FILE.json]

Deviceless ahead-of-time compilation (jax.experimental.topologies with an XLA GPU target config):
XLA runs its whole GPU pipeline, Triton's compile of every ``pallas_call`` and ptxas included, for
the device the config describes (``--target-config``, default an H100 SXM: sm_90, 132 SMs, 228 KiB
of shared memory a block). What it shows, before any GPU time is spent: that each kernel compiles
for sm_90 at each tile size, its launch (grid, 128-thread programs, shared memory), and the update's
kernel sequence for conv_impl=matmul and =implicit. What it cannot show: any time. XLA cannot
autotune without the device either, so its GEMM choices here are its defaults, not the GPU's.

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
LAUNCH = re.compile(r"^\d+: (\w+) \[[^\]]*\] (\S+)(?: grid: \[(\d+), (\d+), (\d+)\] threads: "
                    r"\[(\d+), \d+, \d+\]\s+shared_memory: (\d+) bytes)?")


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
          row.update(grid=[int(gx), int(gy), int(gz)], programs=int(gx) * int(gy) * int(gz),
                     threads=int(th), shared_memory=int(sm))
        out.append(row)
  return compiled, out


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--seeds", type=int, default=16)
  p.add_argument("--batch", type=int, default=64)
  p.add_argument("--blocks", default="64x128,128x128,128x64,64x64", help="BLOCK_MxBLOCK_N tiles")
  p.add_argument("--target-config", default=None, help="an XLA GpuTargetConfig text proto (default: H100)")
  p.add_argument("--no-update", action="store_true", help="only the layers")
  p.add_argument("--out", default=None)
  args = p.parse_args(argv)
  from jax.experimental import topologies
  from jax.sharding import NamedSharding, PartitionSpec

  from sfjax.agent import implicit_gemm, layers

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
  for name, size, cin, cout, k, s, pad, transposed in implicit_gemm.PAPER_LAYERS:
    op = layers.conv_transpose2d_implicit if transposed else layers.conv2d_implicit
    x, w = sds((K, B, size, size, cin), jnp.bfloat16), sds((K, k, k, cin, cout), jnp.bfloat16)
    loss = lambda x, w: jnp.sum(op(x, w, (s, s), pad, "pallas").astype(jnp.float32))
    for bm, bn in tiles:  # the module's tile sizes are read when a kernel is traced
      implicit_gemm.BLOCK_M, implicit_gemm.BLOCK_N = bm, bn
      row = dict(layer=name, tile=f"{bm}x{bn}")
      t = time.perf_counter()
      try:
        _, seq = thunks(lower(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1))), x, w), dump_root)
        row.update(compile_s=round(time.perf_counter() - t, 1),
                   kernels=[r for r in seq if r["name"].startswith("shift_matmul")],
                   other_launches=sum(1 for r in seq if not r["name"].startswith("shift_matmul")))
        desc = "  ".join(f"{r['name']} {r['programs']} x{r['threads']} {r['shared_memory'] // 1024} KiB"
                         for r in row["kernels"])
        print(f"{name:7s} {bm:3d}x{bn:<3d} ok  {desc}", flush=True)
      except Exception as e:  # noqa: BLE001 -- report every failure, then exit 1
        row["error"] = f"{type(e).__name__}: {e}"[:4000]
        failed.append(f"{name} {bm}x{bn}")
        print(f"{name:7s} {bm:3d}x{bn:<3d} FAILED {row['error'][:800]}", flush=True)
      report["layers"].append(row)
  implicit_gemm.BLOCK_M, implicit_gemm.BLOCK_N = tiles[0]
  if not args.no_update:
    import sfjax
    from sfjax.agent import trainer
    from sfjax.agent.config import AgentConfig, NetworkConfig, RunConfig

    report["update"] = {}
    for impl in ("matmul", "implicit"):
      net = dataclasses.replace(NetworkConfig(), dtype="bfloat16", conv_impl=impl)
      stage = trainer.make_stage(dataclasses.replace(AgentConfig(), replay_capacity=4096), net,
                                 RunConfig(num_envs=80), sfjax.make_env("map3"), 0)
      state = jax.tree_util.tree_map(lambda a: sds((K,) + a.shape, a.dtype), stage.abstract_state())
      t = time.perf_counter()
      try:
        _, seq = thunks(lower(jax.vmap(stage.learner.update), state), dump_root)
        kinds = {}
        for r in seq:
          kinds[r["kind"]] = kinds.get(r["kind"], 0) + 1
        launches = [r for r in seq if "programs" in r]
        row = dict(compile_s=round(time.perf_counter() - t, 1), thunks=kinds, launches=len(launches),
                   triton_kernels=sorted({r["name"] for r in launches if r["name"].startswith("shift_matmul")}))
        print(f"update  {impl:8s} ok  {len(launches)} kernel launches, {len(row['triton_kernels'])} "
              f"Pallas kernels, thunks {kinds}", flush=True)
      except Exception as e:  # noqa: BLE001
        row = dict(error=f"{type(e).__name__}: {e}"[:4000])
        failed.append(f"update {impl}")
        print(f"update  {impl:8s} FAILED {row['error'][:800]}", flush=True)
      report["update"][impl] = row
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
