# Inverse soft-Q imitation (Garg et al. 2021; Wulfmeier et al. 2024's LM form): the logits
# over the allowed actions are soft Q-values; loss −log π + λ (Q − γ V')², V' from the same
# teacher-forced pass (about a BC step's cost). iq_lambda 0 with iq_action_set vocabulary is BC.
task: summarize
num_train_epochs: 10
learning_rate: 0.001
per_device_train_batch_size: 16
iq_lambda: 1.0
discount: 1.0
iq_action_set: allowed
iq_online: false
