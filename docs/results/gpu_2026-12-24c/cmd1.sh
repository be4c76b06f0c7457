# Device command 1 (forty-first session): Map4 at the GPU runs' size through scripts/bank_map.py,
# two processes on the one GPU, 150,000 env steps, 3 seeds each:
#  - SF-RL with both goal options, then ψ refitted from a new initialisation on the frozen φ and ω,
#    by Eq. 6 and by DQN's loss on ψᵀω (20,000 updates each);
#  - DQN, then its linear Q head refitted from a new initialisation on its frozen φ (the control).
source docs/results/gpu_2026-12-24c/env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/device.txt
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
R="--refit-psi 20000 --refit-fresh"
$B --steps 150000 $R --refit-loss sf,q --variants kind=sf_rl+goal_samples=16+goal_transitions=16 \
   --out $OUT/map4_sf_gs_gt_refit.json > $OUT/map4_sf_gs_gt_refit.log 2>&1 &
$B --steps 150000 $R --refit-loss q --variants kind=dqn --out $OUT/map4_dqn_refit.json > $OUT/map4_dqn_refit.log 2>&1 &
wait
tail -n 30 $OUT/*.log | cut -c1-400
