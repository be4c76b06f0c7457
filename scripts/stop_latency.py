"""How long a tiny real run takes to stop on SIGTERM sent during its first compiles.

    python scripts/stop_latency.py TREE RUN_DIR     # TREE: the checkout whose sfjax runs

It starts ``python -m sfjax.train task=map1 agent=sf_rl preset=cpu ...`` (a tiny real run on the
CPU) with TREE on PYTHONPATH, sends SIGTERM as soon as metrics.jsonl has its first row (the A*
test: the first periodic test's and the chunk's compiles are then in flight), and prints how
long the process took to exit after it, its exit status and what it left.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

tree, run_dir = sys.argv[1], sys.argv[2]
shutil.rmtree(run_dir, ignore_errors=True)
args = [
    sys.executable,
    "-m",
    "sfjax.train",
    "task=map1",
    "agent=sf_rl",
    "preset=cpu",
    "env.image_size=16",
    "run.num_envs=2",
    "run.chunk_steps=200",
    "run.steps_per_stage=2000",
    "run.eval_every=1000",
    "log.progress=false",
    "log.tensorboard=false",
    "log.plots=false",
    f"hydra.run.dir={run_dir}",
]
env = {**os.environ, "PYTHONPATH": tree, "JAX_PLATFORMS": "cpu"}
t0 = time.monotonic()
p = subprocess.Popen(args, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
metrics = os.path.join(run_dir, "metrics.jsonl")
while not (os.path.exists(metrics) and os.path.getsize(metrics) > 0):
    time.sleep(0.05)
    if p.poll() is not None:
        print(p.stdout.read())
        sys.exit("ended early")
ts = time.monotonic()
rows0 = [json.loads(l)["event"] for l in open(metrics)]
p.send_signal(signal.SIGTERM)
out, _ = p.communicate()
te = time.monotonic()
rows = [json.loads(l) for l in open(metrics)]
print(f"signal at {ts - t0:.1f} s after start (rows then: {rows0}), exit {te - ts:.1f} s after it, rc {p.returncode}")
print("rows at exit:", [r["event"] for r in rows])
print(
    "checkpoints:",
    sorted(os.listdir(os.path.join(run_dir, "checkpoints")))
    if os.path.isdir(os.path.join(run_dir, "checkpoints"))
    else None,
)
print("\n".join(out.strip().splitlines()[-4:]))
