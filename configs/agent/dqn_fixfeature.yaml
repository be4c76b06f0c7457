# @package agent
# DQN-FixFeature: stage k>0 freezes k-1's conv layers, trains the rest
kind: dqn
transfer: fix_features
lr: 2.5e-5
