# @package agent
# SF-RL from scratch on every stage (Sec. III; Table 1 'SF-RL') in the form that learns: a full
# target network, unit-norm φ and a Q loss that shapes φ (agent.sf_target, phi_norm, sf_q_weight,
# recon_weight: sfjax/agent/config.py; the ablation is in docs/RESULTS.md, "SF-RL that learns").
# agent=sf_rl_paper is the paper's text.
kind: sf_rl
transfer: none
lr: 2.5e-5
