# @package agent
# SF-RL, new goal in the same maze: stage k>0 learns omega^k and the psi heads (Eq. 10), theta_phi fixed
kind: sf_rl
transfer: omega_psi
lr: 2.5e-5
