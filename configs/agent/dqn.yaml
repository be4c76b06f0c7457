# @package agent
# DQN (Mnih et al. 2015) from scratch on every stage
kind: dqn
transfer: none
lr: 2.5e-5
