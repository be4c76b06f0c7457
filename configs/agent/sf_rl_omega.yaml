# @package agent
# SF-RL, new goal in the same maze (Sec. IV, first kind of transfer): stage k>0 keeps theta_phi, psi
# and the decoder of k-1 and learns only the reward weights omega^k (Q^k = psi^T omega^k)
kind: sf_rl
transfer: omega
lr: 2.5e-5
