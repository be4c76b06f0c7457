# @package agent
# SF-RL-Transfer: stage k>0 keeps theta_phi, theta_psi of k-1, adds psi^k, omega^k, B^i (Eq. 10/11)
kind: sf_rl
transfer: sf_transfer
lr: 2.5e-5
