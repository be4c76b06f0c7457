# @package agent
# SF-RL from scratch on every stage (Sec. III; Table 1 'SF-RL')
kind: sf_rl
transfer: none
lr: 2.5e-5
