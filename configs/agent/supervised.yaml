# @package agent
# Supervised imitation of A* (perfect localisation in training only), lr 2.5e-4 (paper)
kind: supervised
transfer: none
lr: 2.5e-4
