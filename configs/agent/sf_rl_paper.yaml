# @package agent
# SF-RL as the paper's text (Sec. III): only θ_ψ has a target copy, φ unbounded and shaped by
# Eq. 7 alone (reconstruction at weight 1), no Q loss. Beside agent=sf_rl, which learns.
kind: sf_rl
transfer: none
lr: 2.5e-5
sf_target: psi
phi_norm: none
sf_q_weight: 0.0
recon_weight: 1.0
