# @package agent
# DQN-Finetune: stage k>0 starts from all of k-1's weights
kind: dqn
transfer: finetune
lr: 2.5e-5
