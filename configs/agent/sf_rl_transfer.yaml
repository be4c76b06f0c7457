# @package agent
# SF-RL-Transfer: stage k>0 keeps theta_phi, theta_psi of k-1, adds psi^k, omega^k, B^i (Eq. 10/11),
# in agent=sf_rl's learning form (the target network copies θ_φ, every θ_ψ^i and ω^k; the Q loss is
# on the current head). agent=sf_rl_transfer_paper is the paper's text.
kind: sf_rl
transfer: sf_transfer
lr: 2.5e-5
