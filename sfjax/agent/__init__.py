"""SF-RL agent: networks (Fig. 3), losses (Eq. 6, 7, 10, 11, DQN, supervised), task transfer."""

from sfjax.agent.losses import (
    dqn_loss,
    feature_regression_loss,
    feature_transfer_loss,
    q_from_sf,
    q_old_task,
    reconstruction_loss,
    reward_loss,
    reward_recon_loss,
    sf_td_loss,
    sf_transfer_td_loss,
    supervised_loss,
)
from sfjax.agent.networks import (
    Decoder,
    DQNNetwork,
    Encoder,
    FeatureMaps,
    RewardWeights,
    SFHead,
    SFNetwork,
    SupervisedNetwork,
    preprocess_obs,
)
from sfjax.agent.tasks import (
    TaskMemory,
    active_tasks,
    all_omegas,
    feature_regression_inputs,
    init_stage_from,
    masked_optimizer,
    new_memory,
    old_task_features,
    push_task,
    q_current_task,
    q_values_all_tasks,
    sf_head_mask,
    slot_update_mask,
    trainable_labels,
    trainable_mask,
)
