# @package agent
# SF-RL-Transfer as the paper's text (Sec. IV, Eqs. 8-11), with agent=sf_rl_paper's SF-RL.
kind: sf_rl
transfer: sf_transfer
lr: 2.5e-5
sf_target: psi
phi_norm: none
sf_q_weight: 0.0
recon_weight: 1.0
# the old task tested by Eq. 8 (the live heads), as the paper's Sec. IV; Eq. 9 is reported beside it
old_task_eq: 8
