#!/usr/bin/env bash
# SF-RL's learning form on the CPU surrogate of Map4 (sfjax.analysis.surrogate: the live MJX env at
# 16 x 16, the tests' tiny network, the GPU runs' schedule with the target copied every 1,000
# updates), each of its changes taken back alone; 8 seeds a cell as 4 programs of 2 vmapped seeds
# (seed keys 0-3, the pairs of the paper form's and DQN's published cells,
# docs/results/cpu_2026-12-24b). One run after another (nice 19: it takes the CPU's idle time).
#   scripts/sf_cpu_ablation.sh OUT_DIR [CELL...]      CELL: learn, t5000, no_q, psi_target, no_norm, recon1
set -u
out=${1:?usage: scripts/sf_cpu_ablation.sh OUT_DIR [CELL...]}
shift
mkdir -p "$out"
L="kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=10+recon_weight=0.1"
declare -A V=(
  [learn]=$L
  [t5000]=$L+target_update_every=5000
  [no_q]=kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=0+recon_weight=0.1
  [psi_target]=kind=sf_rl+sf_target=psi+phi_norm=l2+sf_q_weight=10+recon_weight=0.1
  [no_norm]=kind=sf_rl+sf_target=full+phi_norm=none+sf_q_weight=10+recon_weight=0.1
  [recon1]=kind=sf_rl+sf_target=full+phi_norm=l2+sf_q_weight=10+recon_weight=1.0
)
cells=("$@")
[ ${#cells[@]} -gt 0 ] || cells=(learn t5000 no_q psi_target no_norm recon1)
export JAX_PLATFORMS=cpu
for c in "${cells[@]}"; do
  for k in 0 1 2 3; do
    f=$out/map4_live_${c}_s$k.json
    [ -f "$f" ] && continue
    nice -n 19 python -m sfjax.analysis.surrogate --image-bank 0 --pose-horizon 0 --steps 100000 --seeds 2 --seed $k \
      --variants "${V[$c]}" --out "$f" > "$out/map4_live_${c}_s$k.log" 2>&1 || echo "$c s$k: exit status $?"
  done
done
